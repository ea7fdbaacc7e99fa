"""``evvo eval-disparity``: sparse disparity against the simulator's GT tracks.

At every frame, each GT track visible in both cameras gives a rectified frame-camera position
and its GT disparity; the method predicts the disparity there. Metrics over the points with a
prediction: MAE and RMSE (px), 1PE and 4PE (fraction of errors above 1 and 4 px), as in the
paper; ``coverage`` is the fraction of points that got one (the classical matcher rejects weak
matches).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from evvo.config import DisparityMethod, EvvoConfig
from evvo.errors import ConfigError, GroundTruthError
from evvo.outputs import prepare_out_dir, writing_to
from evvo.sequence.m3ed import Sequence
from evvo.sequence.tracks_gt import TracksGroundTruth

PE4_PX = 4.0  # 4PE: the share of points off by more than this


def disparity_metrics(predicted: np.ndarray, gt: np.ndarray) -> dict:
    valid = np.isfinite(predicted)
    err = np.abs(predicted[valid] - gt[valid])
    if len(err) == 0:
        return {
            "mae_px": None,
            "rmse_px": None,
            "pe1": None,
            "pe4": None,
            "num_points": 0,
            "coverage": 0.0,
        }
    return {
        "mae_px": float(err.mean()),
        "rmse_px": float(np.sqrt((err**2).mean())),
        "pe1": float((err > 1).mean()),
        "pe4": float((err > PE4_PX).mean()),
        "num_points": len(err),
        "coverage": float(valid.mean()),
    }


def scale_metrics(scale_px: np.ndarray, abs_error_px: np.ndarray, name: str = "scale") -> dict:
    """How a predicted error scale or sigma (N,) ranks absolute errors (N,): Spearman rank
    correlation (tied ranks averaged: NaN for a constant scale), its mean (``mean_<name>_px``)
    against the MAE (a calibrated Laplace scale b is the expected |error|; a sigma is sqrt(2)
    b), and the MAE / share above 2 px of the half and the 70 % with the smallest scale."""
    from scipy.stats import rankdata

    with np.errstate(invalid="ignore", divide="ignore"):
        spearman = np.corrcoef(rankdata(scale_px), rankdata(abs_error_px))[0, 1]
    out = {
        "spearman": float(spearman),
        f"mean_{name}_px": float(scale_px.mean()),
        "mae_px": float(abs_error_px.mean()),
    }
    for share in (0.5, 0.7):
        kept = abs_error_px[scale_px <= np.quantile(scale_px, share)]
        out[f"kept_{round(100 * share)}"] = {
            "mae_px": float(kept.mean()),
            "above_2px": float((kept > 2).mean()),
        }
    return out


def errors_by_disparity(
    predicted: np.ndarray,
    gt: np.ndarray,
    bin_px: float = 5.0,
    sigma_px: np.ndarray | None = None,
    on_edge: np.ndarray | None = None,
) -> list[dict]:
    """Where the errors are: per GT-disparity bin [lo, lo + bin_px), the points with a
    prediction, MAE, bias (mean signed error, px) and 4PE (share off by more than 4 px): a
    regression towards the common disparities shows as a positive bias at small and a negative
    one at large disparities, gross mismatches (a match on another surface) as a large 4PE.
    With the predictions' sigmas ``sigma_px`` (N,), also their median per bin
    (``sigma_median_px``): whether the uncertainty flags the bin's errors. With the points'
    depth-edge flags ``on_edge`` (N,) bool, the share of the bin's points on a depth edge
    (``edge_share``) and the 4PE of the others (``pe4_flat``, when there are any): whether the
    gross mismatches are the corners that straddle two surfaces."""
    valid = np.isfinite(predicted)
    predicted, gt = predicted[valid], gt[valid]
    sigma = None if sigma_px is None else np.asarray(sigma_px, np.float64)[valid]
    edge = None if on_edge is None else np.asarray(on_edge, bool)[valid]
    if len(gt) == 0:
        return []
    rows = []
    for lo in np.arange(0.0, float(gt.max()) + bin_px, bin_px):
        m = (gt >= lo) & (gt < lo + bin_px)
        if m.any():
            signed = predicted[m] - gt[m]
            row = {
                "gt_from_px": float(lo),
                "gt_to_px": float(lo + bin_px),
                "num_points": int(m.sum()),
                "mae_px": float(np.abs(signed).mean()),
                "bias_px": float(signed.mean()),
                "pe4": float((np.abs(signed) > PE4_PX).mean()),
            }
            if sigma is not None and np.isfinite(sigma[m]).any():
                row["sigma_median_px"] = float(np.nanmedian(sigma[m]))
            if edge is not None:
                row["edge_share"] = float(edge[m].mean())
                flat = m & ~edge
                if flat.any():
                    row["pe4_flat"] = float((np.abs(predicted[flat] - gt[flat]) > PE4_PX).mean())
            rows.append(row)
    return rows


def gt_disparity_samples(
    gt_tracks: TracksGroundTruth, frame_times_us: np.ndarray
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Frame time -> (rectified frame positions (K, 2), GT disparities (K,))."""
    if not gt_tracks.has_disparity:
        raise GroundTruthError(f"{gt_tracks.path}: no GT disparity (an aligned-rig sequence?)")
    out: dict[int, tuple[list, list]] = {}
    frames = set(frame_times_us.tolist())
    for k in range(len(gt_tracks)):
        tr = gt_tracks.track(k)
        both = tr.visible["ovc/left"] & tr.visible["prophesee/left"]
        for t, uv, d in zip(
            tr.t_us[both], tr.uv_rect["ovc/left"][both], tr.disparity_px[both], strict=True
        ):
            if int(t) in frames:
                entry = out.setdefault(int(t), ([], []))
                entry[0].append(uv)
                entry[1].append(d)
    return {t: (np.array(uv, np.float64), np.array(d, np.float64)) for t, (uv, d) in out.items()}


def corner_frame_times(seq: Sequence, frame_times_us: np.ndarray) -> list[int]:
    """The frame stamps at which corners get a GT disparity: those the GT poses cover (the
    depth maps are looked up through them); a clear error without depth or pose GT."""
    for name, gt in (("depth", seq.depth_gt), ("pose", seq.pose_gt)):
        if gt is None:
            raise GroundTruthError(
                f"{seq.name}: --points corners needs the {name} GT (<seq>_{name}_gt.h5)"
            )
    covered = seq.pose_gt.covers(frame_times_us)
    if not covered.any():
        raise GroundTruthError(f"{seq.name}: no frame lies within the GT poses' time span")
    return [int(t) for t in frame_times_us[covered]]


class CornerDisparity:
    """Harris corners of a rectified frame (as the pipeline detects them) with their GT
    disparity from the depth maps; corners without one (no surface, a depth jump at the pixel)
    are left out."""

    def __init__(self, seq: Sequence, rect, config: EvvoConfig):
        from evvo.frontend.depth import GTDepth, GTDisparity

        self.features = config.features
        self.gt = GTDisparity(
            GTDepth(seq, config), rect, config.data.event_camera, config.data.frame_camera
        )

    EDGE_OFFSETS_PX = np.stack(np.meshgrid(np.arange(-4, 5, 2), np.arange(-4, 5, 2)), -1)

    def __call__(self, image_rect: np.ndarray, t_us: int) -> tuple[np.ndarray, np.ndarray]:
        from evvo.frontend import features

        uv = features.detect(image_rect, self.features, np.zeros((0, 2))).astype(np.float64)
        d = self.gt.at("frame", uv, t_us) if len(uv) else np.zeros(0)
        ok = np.isfinite(d)
        return uv[ok], d[ok]

    def on_depth_edge(self, uv_rect: np.ndarray, t_us: int, spread_px: float = 0.5):
        """(N,) bool: the GT disparity varies by ``spread_px`` or more within +-4 px of each
        rectified frame position (N, 2): a depth edge."""
        if not len(uv_rect):  # a frame without corners
            return np.zeros(0, bool)
        offsets = self.EDGE_OFFSETS_PX.reshape(-1, 2)
        around = (uv_rect[:, None, :] + offsets[None]).reshape(-1, 2)
        d = self.gt.at("frame", around, t_us).reshape(len(uv_rect), -1)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbourhoods
            return (np.nanmax(d, axis=1) - np.nanmin(d, axis=1)) >= spread_px


def evaluate_disparity(
    sequence: str,
    data_root=None,
    method: str = "classical",
    config: EvvoConfig | None = None,
    out_dir: Path | None = None,
    points: str = "tracks",
    on_result: Callable[[dict], None] | None = None,
) -> dict:
    """Metrics of ``method`` at the GT tracks' points (``points="tracks"``) or at the Harris
    corners the pipeline detects in every rectified frame (``"corners"``, GT from the depth
    maps; with ``by_depth_edge``: the corners on depth edges and the flat ones apart).

    ``out_dir`` is created and checked before the work (a one-line
    :class:`~evvo.errors.OutputError`); ``on_result`` gets the result before
    metrics.json and points.csv are written there (the CLI shows it, so a failing write loses
    no figure)."""
    from evvo.frontend.depth import matcher_class, side_by_side_rectification

    config = config or EvvoConfig()
    method = DisparityMethod(method)
    if method == DisparityMethod.gt:
        raise ConfigError("--disparity gt is the reference; choose learned or classical")
    if points not in ("tracks", "corners"):
        raise ConfigError(f"--points '{points}': choose tracks or corners")
    out_dir = prepare_out_dir(out_dir)
    with Sequence.open(sequence, data_root) as seq:
        rect = side_by_side_rectification(seq, config, "evvo eval-disparity")
        frames = seq.frames(config.data.frame_camera)
        if points == "tracks":
            if not seq.paths.tracks_gt.is_file():
                raise GroundTruthError(
                    f"{seq.paths.tracks_gt}: no GT tracks (simulated only; --points corners "
                    "needs only the depth and pose GT)"
                )
            samples = gt_disparity_samples(
                TracksGroundTruth(seq.paths.tracks_gt, rect), frames.ts_us
            )
            times = sorted(samples)
        else:
            times = corner_frame_times(seq, frames.ts_us)
        matcher = matcher_class(method)(seq, config, rect)
        corners = CornerDisparity(seq, rect, config) if points == "corners" else None
        context = PointContext(seq, rect, config) if out_dir is not None else None
        predicted, sigmas, reference, edge, rows = [], [], [], [], []
        for t in times:
            frame = frames.at(t)  # read once: the corners, the context and the matcher share it
            if corners is not None or context is not None:
                image = rect.frame.rectify_image(frame.image)
            if corners is not None:
                uv, d_gt = corners(image, t)
                edge.append(corners.on_depth_edge(uv, t))
            else:
                uv, d_gt = samples[t]
            d, sigma = matcher(frame, uv)
            predicted.append(d)
            sigmas.append(sigma)
            reference.append(d_gt)
            if context is not None:
                on_edge = edge[-1] if corners is not None else None
                check = getattr(matcher, "last_check", None)
                rows += context.rows(image, t, uv, d_gt, d, sigma, on_edge, check)
    if not predicted:
        raise GroundTruthError(f"{sequence}: no GT track visible in both cameras at a frame")
    predicted, reference = np.concatenate(predicted), np.concatenate(reference)
    if not len(reference):  # --points corners: no corner with a GT disparity in any frame
        raise GroundTruthError(
            f"{sequence}: no Harris corner with a GT disparity in any of {len(times)} frames "
            "(no corner detected, or none on a surface of the depth maps)"
        )
    sigma = np.concatenate(sigmas)
    valid = np.isfinite(predicted) & np.isfinite(sigma)
    per_feature = valid.any() and np.ptp(sigma[valid]) > 0  # the uncertainty head's sigma
    edge = np.concatenate(edge) if corners is not None else None
    result = disparity_metrics(predicted, reference)
    result.update(
        disparity=method.value,
        points=points,
        by_gt_disparity=errors_by_disparity(
            predicted, reference, sigma_px=sigma if per_feature else None, on_edge=edge
        ),
        gt_disparity_range_px=[float(np.min(reference)), float(np.max(reference))],
    )
    if edge is not None:
        result["by_depth_edge"] = {
            name: {
                **disparity_metrics(predicted[m], reference[m]),
                **_bias(predicted[m], reference[m]),
            }
            for name, m in (("edge", edge), ("flat", ~edge))
        }
    if per_feature:
        result["uncertainty"] = scale_metrics(
            sigma[valid], np.abs(predicted[valid] - reference[valid]), name="sigma"
        )
    max_sigma = config.disparity.max_sigma_px
    if max_sigma is not None:  # what the pipeline keeps
        kept = sigma <= max_sigma
        result["kept_by_max_sigma"] = {
            "max_sigma_px": max_sigma,
            "share": float(kept[np.isfinite(predicted)].mean()) if valid.any() else 0.0,
            **disparity_metrics(predicted[kept], reference[kept]),
        }
    if on_result is not None:
        on_result(result)
    if out_dir is not None:
        with writing_to(out_dir, "the metrics and points"):
            (out_dir / "metrics.json").write_text(json.dumps(result, indent=2))
            write_points_csv(out_dir / "points.csv", rows)
    return result


class PointContext:
    """What the matchers had to work with at each point, for ``points.csv``: the events of the
    ``POINT_EVENT_WINDOW_US`` before the frame inside the square around the GT match in the
    rectified event image, and the share of the rectified frame's gradient energy (Sobel,
    squared) along the disparity axis inside the square around the point (a small share: an
    aperture problem along the search axis). The square is the learned network's view, 31 px
    of the image it sees (31 x ``disparity.learned_downsample`` px here)."""

    PATCH_PX = 31

    def __init__(self, seq: Sequence, rect, config: EvvoConfig):
        from evvo.frontend.disparity_learned import downsample_factor

        self.rect = rect
        self.events = seq.events(config.data.event_camera)
        k = downsample_factor(rect.focal_px, config.disparity.learned_downsample)
        self.side_px = self.PATCH_PX * k

    def rows(self, image, t_us: int, uv, d_gt, d, sigma, on_edge, check=None) -> list[tuple]:
        """One row per point (``POINTS_COLUMNS``) at frame time ``t_us``, rectified frame
        ``image`` (H, W), points (N, 2) with GT / predicted disparity and sigma (N,), depth-edge
        flags (N,) or None, and the learned matcher's near check of these points
        (``LearnedMatcher.last_check``) or None (empty columns)."""
        from evvo.frontend.depth import pixel_values
        from evvo.frontend.disparity_classical import event_count_image

        axis, size = int(self.rect.axis), (self.side_px, self.side_px)
        w = self.events.read(max(0, t_us - POINT_EVENT_WINDOW_US), t_us)
        count = event_count_image(self.rect.event.rectify_events(w.x, w.y), self.rect.size)
        boxed = cv2.boxFilter(count, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
        match = np.array(uv, np.float64).reshape(-1, 2)
        match[:, axis] += self.rect.disparity_sign * np.asarray(d_gt, np.float64)
        img = image.astype(np.float32)
        energy = [cv2.boxFilter(cv2.Sobel(img, cv2.CV_32F, *o) ** 2, -1, size) for o in _SOBEL]
        along = pixel_values(energy[axis], uv) / np.maximum(
            pixel_values(energy[0] + energy[1], uv), 1e-12
        )
        events = pixel_values(boxed, match)
        flags = [""] * len(uv) if on_edge is None else [str(int(e)) for e in on_edge]
        if check is None:
            checked = [("",) * len(CHECK_COLUMNS)] * len(uv)
        else:
            checked = list(zip(*(check[key] for key in CHECK_COLUMNS.values()), strict=True))
        return [
            (t_us * 1e-6, *p, g, e, s, f, n, a, *c)
            for p, g, e, s, f, n, a, c in zip(
                np.asarray(uv).tolist(), d_gt, d, sigma, flags, events, along, checked, strict=True
            )
        ]


POINT_EVENT_WINDOW_US = 20_000  # the learned network's trained window
POINTS_COLUMNS = (
    "t_s",
    "u_px",
    "v_px",
    "gt_disparity_px",
    "disparity_px",
    "sigma_px",
    "on_depth_edge",
    "events_at_gt_match",
    "axis_gradient_share",
)
# the learned matcher's near check at each point (``LearnedMatcher.last_check``; empty when
# there is none): column -> key
CHECK_COLUMNS = {
    "learned_before_check_px": "learned_px",
    "check_classical_px": "classical_px",
    "check_score": "score",
    "check_score_at_learned": "score_at_learned",
}
_SOBEL = ((1, 0), (0, 1))  # (dx, dy): the gradient along u, along v


def write_points_csv(path: Path, rows: list[tuple]) -> None:
    """``points.csv``: a header of ``POINTS_COLUMNS``, then one line per point."""
    import csv

    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow((*POINTS_COLUMNS, *CHECK_COLUMNS))
        writer.writerows(rows)


def _bias(predicted: np.ndarray, gt: np.ndarray) -> dict:
    valid = np.isfinite(predicted)
    return {"bias_px": float((predicted[valid] - gt[valid]).mean()) if valid.any() else None}
