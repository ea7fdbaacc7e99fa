"""Backend on synthetic landmarks: known poses, noisy observations with outliers."""

import numpy as np
import pytest

from evvo.backend.geometry import project_pinhole, se3_exp, transform_points
from evvo.backend.odometry import Odometry
from evvo.backend.pnp import solve_pnp
from evvo.backend.smoother import PinholeCamera
from evvo.config import BackendConfig, SmootherKind
from evvo.sequence.calib import invert_se3

K = np.array([[250.0, 0, 160], [0, 250.0, 90], [0, 0, 1]])
SIZE = (320, 180)


def _trajectory(n: int, dt_us: int = 20_000) -> list[tuple[int, np.ndarray]]:
    """Body poses T_world_body: forward and sideways motion with a slow yaw."""
    out = []
    for i in range(n):
        t = i * dt_us * 1e-6
        xi = np.array(
            [0.02 * np.sin(t), 0.1 * np.sin(0.7 * t), 0.0, 0.3 * np.sin(t), 0.05 * t, 0.4 * t]
        )
        out.append((i * dt_us, se3_exp(xi)))
    return out


def _world_points(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([rng.uniform(-4, 4, n), rng.uniform(-2.5, 2.5, n), rng.uniform(4, 12, n)], 1)


def _observe(points, T_world_body, T_body_cam, rng, noise_px, drift=None):
    """Visible ids, noisy pixels and depths; ``drift`` (N, 2) px is added (drifting tracks)."""
    p_cam = transform_points(invert_se3(T_world_body @ T_body_cam), points)
    uv, front = project_pinhole(K, p_cam)
    visible = front & (uv[:, 0] > 0) & (uv[:, 0] < SIZE[0]) & (uv[:, 1] > 0) & (uv[:, 1] < SIZE[1])
    uv = uv + rng.normal(0, noise_px, uv.shape)
    if drift is not None:
        uv = uv + drift
    return np.flatnonzero(visible), uv[visible], p_cam[visible, 2]


def _event_camera_steps(points_world, n: int, rng, noise_px: float):
    """The steps of one event camera (identity on the body) along ``_trajectory(n)``, world =
    the body at the first step: (i, t_us, T_world_body (4, 4), ids, uv (N, 2), z (N,))."""
    traj = _trajectory(n)
    T0_inv = invert_se3(traj[0][1])
    local = transform_points(T0_inv, points_world)
    for i, (t_us, T_true) in enumerate(traj):
        T_rel = T0_inv @ T_true
        yield (i, t_us, T_rel, *_observe(local, T_rel, np.eye(4), rng, noise_px))


@pytest.mark.parametrize(
    ("smoother", "range_model"),
    [
        (SmootherKind.incremental, "range"),
        (SmootherKind.batch, "range"),
        (SmootherKind.incremental, "inverse_range"),
    ],
)
def test_odometry_recovers_known_poses(smoother, range_model):
    rng = np.random.default_rng(3)
    points = _world_points(rng, 400)
    T_body_frame = se3_exp(np.array([0.01, -0.005, 0.0, 0.0, -0.07, 0.0]))  # camera above
    cameras = {"ev": PinholeCamera(K, np.eye(4)), "fr": PinholeCamera(K, T_body_frame)}
    config = BackendConfig(smoother=smoother, lag_s=0.6, range_model=range_model)
    odo = Odometry(cameras, config)
    T0 = _trajectory(1)[0][1]
    errors, sizes, rejected = [], [], set()
    drifting = rng.random(len(points)) < 0.08
    direction = rng.normal(size=(len(points), 2))
    for i, (t_us, T_true) in enumerate(_trajectory(120)):
        T_rel = invert_se3(T0) @ T_true  # world = body at the first step
        camera = "fr" if (t_us // 20_000) % 3 == 0 else "ev"
        ids, uv, z = _observe(
            transform_points(invert_se3(T0), points),
            T_rel,
            cameras[camera].T_body_cam,
            rng,
            0.5,
            drifting[:, None] * direction * 0.5 * i,  # drifting tracks: 0.5 px per step
        )
        zn = z * (1 + rng.normal(0, 0.01, len(z)))

        def depth_fn(mask, zn=zn):
            return zn[mask], 0.01 * zn[mask]

        pose = odo.process(t_us, camera, ids, uv, depth_fn)
        errors.append(np.linalg.norm(pose.T_world_body[:3, 3] - T_rel[:3, 3]))
        sizes.append(odo.window.window_size)
        rejected |= odo.window.take_rejected()  # what the outputs leave out of landmarks.ply
    errors = np.array(errors)
    path = 0.3 * np.sin(2.4) + 0.05 * 2.4 + 0.4 * 2.4
    assert errors.max() < 0.02 * path, errors.max()
    assert odo.counts.keyframes >= 4 and odo.counts.resets == 0
    assert odo.counts.landmarks_rejected > 0  # drifting tracks were found
    assert not any(drifting[t] for t in odo._track_landmark)  # and none is still used
    assert len(rejected) == odo.counts.landmarks_rejected + odo.counts.landmarks_behind
    assert not rejected & set(odo.landmarks) and not odo.window.take_rejected()
    # the window stays bounded: lag 0.6 s at most ~ 0.6 / 0.02 keyframes
    assert max(s[0] for s in sizes) <= 31


def test_pnp_exact_and_failure():
    rng = np.random.default_rng(0)
    points = _world_points(rng, 50)
    T_true = se3_exp(np.array([0.05, -0.02, 0.01, 0.2, -0.1, 0.3]))
    ids, uv, _ = _observe(points, T_true, np.eye(4), rng, 0.0)
    config = BackendConfig()
    res = solve_pnp(points[ids], uv, K, np.eye(4), config)
    assert res.ok and np.allclose(res.T_world_body, T_true, atol=1e-6)
    few = solve_pnp(points[ids[:5]], uv[:5], K, np.eye(4), config)
    assert not few.ok and "correspondences" in few.reason
    garbage = solve_pnp(points[ids], rng.uniform(0, 300, uv.shape), K, np.eye(4), config)
    assert not garbage.ok and garbage.T_world_body is None


def test_odometry_survives_tracking_loss():
    """Steps with nothing tracked: predicted poses, a restart, never NaN."""
    rng = np.random.default_rng(1)
    points = _world_points(rng, 300)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    for i, t_us, T_rel, ids, uv, z in _event_camera_steps(points, 60, rng, 0.3):  # noqa: B007 (T_rel: the last one is checked below)
        if 20 <= i < 30:
            ids, uv, z = np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0)
        else:
            ids = ids + (1000 if i >= 30 else 0)  # new tracks after the loss

        def depth_fn(mask, z=z):
            return z[mask], 0.01 * z[mask]

        pose = odo.process(t_us, "ev", ids, uv, depth_fn)
        assert np.all(np.isfinite(pose.T_world_body))
    assert odo.counts.resets >= 1
    assert any(f.kind == "restart" for f in odo.failures)
    kinds = [f.kind for f in odo.failures]
    assert odo.failures_by_kind == {k: kinds.count(k) for k in set(kinds)}
    assert np.linalg.norm(pose.T_world_body[:3, 3] - T_rel[:3, 3]) < 0.5


def test_frames_before_any_depth_are_no_failures():
    """The first steps of a run, before any track has a depth: no landmark to localise
    against, the prediction stands, nothing counts as a PnP failure; then landmarks start."""
    rng = np.random.default_rng(2)
    points = _world_points(rng, 300)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    for i, t_us, T_rel, ids, uv, z in _event_camera_steps(points, 20, rng, 0.3):  # noqa: B007 (T_rel: the last one is checked below)

        def depth_fn(mask, z=z, known=i >= 8):
            d = z[mask] if known else np.full(int(mask.sum()), np.nan)
            return d, 0.01 * d

        pose = odo.process(t_us, "ev", ids, uv, depth_fn)
        assert np.all(np.isfinite(pose.T_world_body))
    assert odo.counts.pnp_failed == 0 and odo.counts.resets == 0 and not odo.failures
    assert odo.counts.landmarks_created > 0 and odo.counts.pnp_ok > 0
    assert np.linalg.norm(pose.T_world_body[:3, 3] - T_rel[:3, 3]) < 0.1


def test_steps_before_the_first_map_are_localised_against_it():
    """Steps before any track has a depth wait (nothing settled); when the first map comes,
    each is localised against it by PnP, so the motion of the first steps is not lost; the
    first stays at the identity (world = the first processed pose); every step is given out
    once, in time order."""
    rng = np.random.default_rng(2)
    points = _world_points(rng, 300)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    truth, out = {}, []
    for i, t_us, T_rel, ids, uv, z in _event_camera_steps(points, 20, rng, 0.3):

        def depth_fn(mask, z=z, known=i >= 8):
            d = z[mask] if known else np.full(int(mask.sum()), np.nan)
            return d, 0.01 * d

        pose = odo.process(t_us, "ev", ids, uv, depth_fn)
        truth[t_us] = T_rel
        settled = odo.settled()
        assert settled or i < 8, i
        if i < 8:  # no map yet: the step carries the prediction, and waits
            assert not settled and np.allclose(pose.T_world_body, np.eye(4))
        out += settled
    out += odo.release_held()
    assert [p.t_us for p in out] == sorted(truth)
    assert np.allclose(out[0].T_world_body, np.eye(4))
    assert odo.counts.steps_localised_late == 8  # all of them (the first then sets the world)
    before_map = [p for p in out if p.t_us < 8 * 20_000]
    moved_m = np.linalg.norm(truth[7 * 20_000][:3, 3])
    errors_m = [np.linalg.norm(p.T_world_body[:3, 3] - truth[p.t_us][:3, 3]) for p in before_map]
    assert moved_m > 0.05 and max(errors_m) < 0.01, (moved_m, errors_m)
    # the whole run stays in that world: the last pose is where the camera is
    assert np.linalg.norm(out[-1].T_world_body[:3, 3] - truth[out[-1].t_us][:3, 3]) < 0.02
    assert odo.counts.pnp_failed == 0 and not odo.failures


def test_a_run_that_never_makes_a_map_gives_out_every_step_at_its_end():
    rng = np.random.default_rng(2)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    steps = list(_event_camera_steps(_world_points(rng, 300), 12, rng, 0.3))
    for _, t_us, _, ids, uv, _ in steps:
        odo.process(t_us, "ev", ids, uv, lambda mask: (np.full(int(mask.sum()), np.nan),) * 2)
        assert not odo.settled()
    held = odo.release_held()
    assert [p.t_us for p in held] == [s[1] for s in steps]
    assert all(np.allclose(p.T_world_body, np.eye(4)) for p in held)
    assert not odo.release_held() and not odo.settled()


def test_a_first_map_too_small_for_pnp_waits_for_more_depths():
    """While the map is empty, a keyframe where fewer tracks than backend.pnp_min_inliers have
    a depth makes no landmark (PnP on them would fail every step after it) and reports it; the
    map starts at the first keyframe with enough, and no step fails PnP."""
    rng = np.random.default_rng(3)
    points = _world_points(rng, 300)
    config = BackendConfig(keyframe_max_interval_s=0.05)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, config)
    first_map_step = None
    for i, t_us, _, ids, uv, z in _event_camera_steps(points, 20, rng, 0.3):
        few = config.pnp_min_inliers - 1 if i < 8 else len(ids)  # depths for 5, then for all

        def depth_fn(mask, z=z, few=few, ids=ids):
            d = np.where(np.isin(ids, ids[:few]), z, np.nan)[mask]
            return d, 0.01 * d

        odo.process(t_us, "ev", ids, uv, depth_fn)
        if first_map_step is None and odo.landmarks:
            first_map_step = i
    assert first_map_step is not None and first_map_step >= 8
    assert odo.counts.pnp_failed == 0 and odo.counts.resets == 0
    # the wait is said once, at its first keyframe
    assert [f.kind for f in odo.failures] == ["map"] and odo.failures[0].t_us < 8 * 20_000
    assert "5 tracks with a depth" in odo.failures[0].detail
    assert odo.counts.landmarks_created >= config.pnp_min_inliers


def test_depth_measured_again_at_keyframes_averages_its_noise():
    """With independent depth noise at every keyframe (a well-calibrated stereo depth), the
    range factor of each later keyframe makes a landmark's depth the average of its
    measurements: the map ends closer to the truth than with the first measurement only."""
    rng_points = np.random.default_rng(4)
    points = _world_points(rng_points, 300)
    local = transform_points(invert_se3(_trajectory(1)[0][1]), points)
    map_errors = {}
    for again in (False, True):
        rng = np.random.default_rng(5)
        config = BackendConfig(range_every_keyframe=again, keyframe_min_parallax_px=2.0)
        odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, config)
        for _, t_us, _, ids, uv, z in _event_camera_steps(points, 60, rng, 0.2):
            noisy = z * (1 + rng.normal(0, 0.08, len(z)))

            def depth_fn(mask, noisy=noisy):
                return noisy[mask], 0.08 * noisy[mask]

            odo.process(t_us, "ev", ids, uv, depth_fn)
        tracked = {j: t for t, j in odo._track_landmark.items()}
        err = [np.linalg.norm(odo.landmarks[j] - local[t]) for j, t in tracked.items()]
        assert len(err) > 30
        map_errors[again] = float(np.median(err))
        assert odo.counts.keyframes >= 5 and odo.counts.resets == 0
    assert map_errors[True] < 0.8 * map_errors[False], map_errors


def test_new_landmark_depth_is_checked_against_the_track_motion():
    """Tracks seen since the start get their depth late; a third of those depths are wrong
    (half the true one: a match across a depth edge). With the look-back check, a new landmark
    must reproject where its track was at the last keyframe: the wrong depths are refused (and
    counted), the right ones kept."""
    points = _world_points(np.random.default_rng(6), 300)
    late = np.arange(len(points)) % 2 == 1  # depth known only from step 25 on
    wrong = late & (np.arange(len(points)) % 3 == 0)
    kept_wrong = {}
    for check_px in (None, 2.0):
        rng = np.random.default_rng(7)
        config = BackendConfig(new_landmark_check_px=check_px, keyframe_min_parallax_px=16.0)
        odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, config)
        created: set[int] = set()  # late tracks that got a landmark
        for i, t_us, _, ids, uv, z in _event_camera_steps(points, 60, rng, 0.2):

            def depth_fn(mask, ids=ids, z=z, i=i):
                d = np.where(wrong[ids], 0.5 * z, z)
                d = np.where(late[ids] & (i < 25), np.nan, d)[mask]
                return d, 0.01 * d

            odo.process(t_us, "ev", ids, uv, depth_fn)
            created.update(t for t in odo._track_landmark if late[t])
        created_late = sorted(created)
        kept_wrong[check_px] = sum(bool(wrong[t]) for t in created_late)
        assert odo.counts.resets == 0 and len(created_late) > 20
        if check_px is None:
            assert odo.counts.motion_rejected == 0
        else:
            assert odo.counts.motion_rejected >= 10
    assert kept_wrong[None] >= 10 and kept_wrong[2.0] <= 0.2 * kept_wrong[None], kept_wrong


def test_window_that_gtsam_cannot_solve_restarts_with_the_map_it_had():
    """An indeterminate system (gtsam names the landmark) restarts the window at that keyframe
    with the other landmarks it sees, at their estimated positions: the map survives, the
    poses stay accurate, and the landmark named is dropped."""
    from evvo.errors import BackendError

    rng = np.random.default_rng(8)
    points = _world_points(rng, 300)
    results = {}
    for fail in (False, True):
        rng = np.random.default_rng(9)
        odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
        update, failed = odo.window.update, []

        def flaky(k, *args, update=update, failed=failed, fail=fail, **kwargs):
            if fail and not failed and k == 3:
                failed.append(k)
                raise BackendError("Indeterminate linear system ... near variable (Symbol: l5)")
            return update(k, *args, **kwargs)

        odo.window.update = flaky
        map_to_keep, kept_tracks = odo._map_to_keep, []
        old_ids, not_final = set(), set()

        def spy(
            error,
            track_ids,
            lm,
            use,
            new,
            new_idx,
            map_to_keep=map_to_keep,
            store=kept_tracks,
            old_ids=old_ids,
        ):
            kept, bad_idx = map_to_keep(error, track_ids, lm, use, new, new_idx)
            seen = set(track_ids[use & (lm >= 0)].tolist())
            store.append((seen, set(track_ids[kept.idx].tolist()), int(track_ids[bad_idx])))
            old_ids.update(kept.old_ids.tolist())
            return kept, bad_idx

        odo._map_to_keep = spy
        errors = []
        for i, t_us, T_rel, ids, uv, z in _event_camera_steps(points, 60, rng, 0.3):

            def depth_fn(mask, z=z, i=i):
                d = z[mask] if i < 20 else np.full(int(mask.sum()), np.nan)  # no new depths
                return d, 0.01 * d

            pose = odo.process(t_us, "ev", ids, uv, depth_fn)
            errors.append(np.linalg.norm(pose.T_world_body[:3, 3] - T_rel[:3, 3]))
            not_final |= odo.window.take_rejected()
        results[fail] = (odo, max(errors), old_ids, not_final)
    odo, worst, old_ids, not_final = results[True]
    assert odo.counts.resets == 1 and odo.counts.landmarks_kept > 20
    # the kept landmarks' old ids are not final: landmarks.ply gets each point once
    assert len(old_ids) == odo.counts.landmarks_kept and old_ids <= not_final
    assert odo.counts.pnp_failed == 0
    ((seen, kept, bad_track),) = kept_tracks  # the one failure, with landmark 5's track
    assert bad_track in seen and kept == seen - {bad_track}  # all but the named one
    assert worst < 0.05 and worst < 3 * results[False][1] + 0.01, (worst, results[False][1])


def test_a_restarted_keyframe_counts_its_rejected_depths_once():
    """A keyframe whose window gtsam cannot solve makes its new landmarks again in each
    replacement window; ``depth_rejected`` counts the tracks without a depth of the attempt
    that stands (here the pose alone: none), not those of every attempt."""
    from evvo.errors import BackendError

    rng = np.random.default_rng(12)
    points = _world_points(rng, 300)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    update, new_landmarks, rejected_at = odo.window.update, odo._new_landmarks, {}

    def failing(k, t_s, T, observations, new, *args, **kwargs):
        if k == 3 and observations:
            raise BackendError("Indeterminate linear system ... near variable (Symbol: l5)")
        return update(k, t_s, T, observations, new, *args, **kwargs)

    def counting(*args, **kwargs):
        before = odo.counts.depth_rejected
        out = new_landmarks(*args, **kwargs)
        k = len(odo.keyframes)
        rejected_at[k] = rejected_at.get(k, 0) + odo.counts.depth_rejected - before
        return out

    odo.window.update, odo._new_landmarks = failing, counting
    for _, t_us, _T, ids, uv, z in _event_camera_steps(points, 60, rng, 0.3):

        def depth_fn(mask, ids=ids, z=z):
            d = np.where(ids % 4 == 0, np.nan, z)[mask]  # a quarter without a disparity
            return d, 0.01 * d

        odo.process(t_us, "ev", ids, uv, depth_fn)
    assert odo.counts.resets == 1 and rejected_at[3] > 0  # three attempts, each counted some
    assert odo.counts.depth_rejected == sum(n for k, n in rejected_at.items() if k != 3) > 0


def test_tracks_without_a_depth_are_triangulated_from_their_motion():
    """Half the tracks never get a depth (no disparity). With ``triangulate_max_rel_sigma``
    those seen at two keyframes become landmarks from their own motion, close to the truth."""
    points = _world_points(np.random.default_rng(10), 300)
    local = transform_points(invert_se3(_trajectory(1)[0][1]), points)
    no_depth = np.arange(len(points)) % 2 == 1
    for limit in (None, 0.3):
        rng = np.random.default_rng(11)
        config = BackendConfig(triangulate_max_rel_sigma=limit, keyframe_min_parallax_px=12.0)
        odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, config)
        errors = []
        for _, t_us, T_rel, ids, uv, z in _event_camera_steps(points, 60, rng, 0.2):

            def depth_fn(mask, ids=ids, z=z):
                d = np.where(no_depth[ids], np.nan, z)[mask]
                return d, 0.01 * d

            pose = odo.process(t_us, "ev", ids, uv, depth_fn)
            errors.append(np.linalg.norm(pose.T_world_body[:3, 3] - T_rel[:3, 3]))
        from_motion = {j: t for t, j in odo._track_landmark.items() if no_depth[t]}
        if limit is None:
            assert odo.counts.landmarks_triangulated == 0 and not from_motion
            continue
        assert odo.counts.landmarks_triangulated >= 20 and len(from_motion) >= 10
        rel = [
            np.linalg.norm(odo.landmarks[j] - local[t]) / local[t][2]
            for j, t in from_motion.items()
        ]
        assert np.median(rel) < 0.05, np.median(rel)
        assert odo.counts.resets == 0 and max(errors) < 0.05


def test_window_failing_again_falls_back_to_the_pose_alone():
    """If the replacement windows fail too (with the kept map, then without), the keyframe
    keeps its predicted pose in a window of its own, and the run goes on."""
    from evvo.errors import BackendError

    rng = np.random.default_rng(12)
    points = _world_points(rng, 300)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    update, calls = odo.window.update, []

    def failing(k, t_s, T, observations, new, *args, **kwargs):
        if k == 3 and observations:  # every attempt at keyframe 3 but the pose alone
            calls.append(k)
            raise BackendError("Indeterminate linear system ... near variable (Symbol: l5)")
        return update(k, t_s, T, observations, new, *args, **kwargs)

    odo.window.update = failing
    for _, t_us, T_rel, ids, uv, z in _event_camera_steps(points, 60, rng, 0.3):  # noqa: B007 (T_rel: the last one is checked below)

        def depth_fn(mask, z=z):
            return z[mask], 0.01 * z[mask]

        pose = odo.process(t_us, "ev", ids, uv, depth_fn)
        assert np.all(np.isfinite(pose.T_world_body))
    assert len(calls) == 3  # the keyframe, then with the kept map, then with fresh depths
    assert odo.counts.resets == 1 and sum(f.kind == "restart" for f in odo.failures) == 3
    assert np.linalg.norm(pose.T_world_body[:3, 3] - T_rel[:3, 3]) < 0.2


def _run_with_noisy_event_steps(config: BackendConfig):
    """Frames (every third step, 0.3 px noise) and event-network steps between them (2 px,
    given as ``pixel_sigma_px``): (odometry, position errors at the event steps (M,))."""
    rng = np.random.default_rng(4)
    points = _world_points(rng, 300)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, config)
    errors = []
    for i, t_us, T_rel, ids, uv, z in _event_camera_steps(points, 90, rng, 0.3):
        at_frame = i % 3 == 0
        if not at_frame:
            uv = uv + rng.normal(0, 2.0, uv.shape)

        def depth_fn(mask, z=z):
            return z[mask], 0.01 * z[mask]

        pose = odo.process(t_us, "ev", ids, uv, depth_fn, at_frame, None if at_frame else 2.0)
        assert np.all(np.isfinite(pose.T_world_body))
        if not at_frame and i > 10:
            errors.append(np.linalg.norm(pose.T_world_body[:3, 3] - T_rel[:3, 3]))
        # the prediction extrapolates from frame (and keyframe) poses only
        assert all(t % 60_000 == 0 for t, _ in odo._history.poses), i
    return odo, np.array(errors)


def test_event_steps_are_fused_with_the_motion_prediction():
    fused, err_fused = _run_with_noisy_event_steps(BackendConfig())
    alone, err_alone = _run_with_noisy_event_steps(BackendConfig(motion_prior_fraction=None))
    assert fused.counts.poses_fused > 40 and alone.counts.poses_fused == 0
    assert fused.counts.pnp_failed == 0 and not fused.failures
    rmse = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert rmse(err_fused) < 0.7 * rmse(err_alone), (rmse(err_fused), rmse(err_alone))


def _written_poses(config: BackendConfig, n: int = 61):
    """The poses :meth:`Odometry.settled` gives out (then ``release_held``) over frames every
    third step and noisy event steps between (as in :func:`_run_with_noisy_event_steps`):
    (poses in the order written, {t_us: true T_world_body}, steps settled with each step)."""
    rng = np.random.default_rng(4)
    points = _world_points(rng, 300)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, config)
    written, truth, per_step = [], {}, []
    for i, t_us, T_rel, ids, uv, z in _event_camera_steps(points, n, rng, 0.3):
        at_frame = i % 3 == 0
        if not at_frame:
            uv = uv + rng.normal(0, 2.0, uv.shape)

        def depth_fn(mask, z=z):
            return z[mask], 0.01 * z[mask]

        odo.process(t_us, "ev", ids, uv, depth_fn, at_frame, None if at_frame else 2.0)
        settled = odo.settled()
        written += settled
        per_step.append(len(settled))
        truth[t_us] = T_rel
    written += odo.release_held()
    return written, truth, per_step, odo


def test_steps_between_frames_written_from_the_frame_poses_around_them():
    now, truth, now_per_step, _ = _written_poses(BackendConfig(between_frames_event_weight=None))
    line, _, per_step, odo = _written_poses(BackendConfig())  # 0: the default
    own, _, _, _ = _written_poses(BackendConfig(between_frames_event_weight=1.0))
    for poses in (now, line, own):  # every step once, in time order
        assert [p.t_us for p in poses] == sorted(truth)
    # held until the next frame: nothing at the steps between, three at a frame
    assert now_per_step[20:] == [1] * len(now_per_step[20:])
    assert per_step[21:30] == [3, 0, 0] * 3
    assert odo.counts.poses_between_frames == 40  # 20 frames after the first, two steps each
    by_t = {p.t_us: p.T_world_body for p in line}
    for t_us in (440_000, 460_000):  # on the line between the frames at 420 and 480 ms
        a, b = by_t[420_000][:3, 3], by_t[480_000][:3, 3]
        f = (t_us - 420_000) / 60_000
        assert np.allclose(by_t[t_us][:3, 3], a + f * (b - a), atol=2e-4)
    # weight 1: the steps' own estimates, only later; the frame steps the same in all three
    assert all(np.allclose(p.T_world_body, q.T_world_body) for p, q in zip(now, own, strict=True))
    assert all(np.allclose(by_t[p.t_us], p.T_world_body) for p in now if p.t_us % 60_000 == 0)
    # the last steps (no frame after them) come out as estimated at the end
    assert np.allclose(line[-1].T_world_body, now[-1].T_world_body)

    def rmse(poses):
        between = [p for p in poses if p.t_us % 60_000 and 200_000 < p.t_us < 1_180_000]
        err = [np.linalg.norm(p.T_world_body[:3, 3] - truth[p.t_us][:3, 3]) for p in between]
        return float(np.sqrt(np.mean(np.square(err))))

    assert rmse(line) < 0.7 * rmse(now), (rmse(line), rmse(now))


def test_steps_between_frames_far_apart_are_written_as_estimated(monkeypatch):
    """Frame poses further apart than MAX_INTERPOLATED_GAP_US (dropped frames), or more steps
    waiting than MAX_HELD_STEPS: the steps between come out as estimated, in order."""
    from evvo.backend import step_poses

    monkeypatch.setattr(step_poses, "MAX_INTERPOLATED_GAP_US", 50_000)  # frames are 60 ms apart
    far, truth, _, odo = _written_poses(BackendConfig())
    now, _, _, _ = _written_poses(BackendConfig(between_frames_event_weight=None))
    assert odo.counts.poses_between_frames == 0 and [p.t_us for p in far] == sorted(truth)
    assert all(np.allclose(p.T_world_body, q.T_world_body) for p, q in zip(far, now, strict=True))
    monkeypatch.setattr(step_poses, "MAX_INTERPOLATED_GAP_US", 250_000)
    monkeypatch.setattr(step_poses, "MAX_HELD_STEPS", 1)  # the second step between lets go
    few, _, per_step, odo = _written_poses(BackendConfig())
    assert [p.t_us for p in few] == sorted(truth) and per_step[21:24] == [1, 0, 2]
    assert odo.counts.poses_between_frames == 0


def test_without_a_velocity_the_event_steps_keep_their_pnp_pose():
    """One pose to extrapolate from gives no velocity: the prediction would pin a moving
    camera to that pose, so PnP stands (the review's case: a run's first steps)."""
    rng = np.random.default_rng(6)
    points = _world_points(rng, 300)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    steps = list(_event_camera_steps(points, 9, rng, 0.3))[::4]  # 80 ms apart: 4 cm
    for i, t_us, T_rel, ids, uv, z in steps:

        def depth_fn(mask, z=z):
            return z[mask], 0.01 * z[mask]

        pose = odo.process(t_us, "ev", ids, uv, depth_fn, i == 0, None if i == 0 else 1.0)
        moved = np.linalg.norm(T_rel[:3, 3])  # from the first pose
        assert np.linalg.norm(pose.T_world_body[:3, 3] - T_rel[:3, 3]) < 0.25 * moved or i == 0
    assert odo.counts.poses_fused == 0 and odo.counts.pnp_ok == 2


def test_failed_steps_between_frames_do_not_restart_the_window():
    """Frames every fourth step, three event steps between them (as the pipeline at 25 Hz
    frames and 10 ms windows). Lost for three frames (12 steps, PnP failing at every one):
    no restart, where counting every step restarted after five. Lost for longer: five failed
    frames in a row restart the window; with no frames at all, twenty failed steps do."""

    def run(lost_steps: int, frames: bool = True) -> Odometry:
        rng = np.random.default_rng(7)
        points = _world_points(rng, 300)
        odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
        for i, t_us, _T, ids, uv, z in _event_camera_steps(points, 100, rng, 0.3):
            lost = 30 <= i < 30 + lost_steps
            at_frame = i % 4 == 0 and not (lost and not frames)
            if lost:
                uv = rng.uniform(0, SIZE[0], uv.shape)  # nothing PnP can use

            def depth_fn(mask, z=z):
                return z[mask], 0.01 * z[mask]

            allowed = at_frame and not lost  # no keyframe on garbage
            pose = odo.process(t_us, "ev", ids, uv, depth_fn, allowed, None if at_frame else 1.5)
            assert np.all(np.isfinite(pose.T_world_body))
        return odo

    def restarts(odo: Odometry) -> list[str]:
        return [f.detail for f in odo.failures if f.kind == "restart"]

    brief = run(12)
    assert brief.counts.pnp_failed >= 12 and not restarts(brief)
    # run.json tells the failed steps between frames apart: 9 of the 12 lost steps
    between = [f for f in brief.failures if f.detail.endswith("between frames (event positions)")]
    assert len(between) == brief.counts.pnp_failed_between_frames >= 9
    assert brief.counts.pnp_failed - brief.counts.pnp_failed_between_frames >= 3
    assert "5 PnP failures in a row" in restarts(run(40))
    assert "20 PnP failures in a row, between frames too" in restarts(run(40, frames=False))


def test_a_starving_map_gives_retired_tracks_a_new_landmark():
    """A third of the tracks drift for a while (their landmarks are found out and their tracks
    retired), then follow their points again; then the other tracks leave the view. The map
    starves, and the retired tracks get new landmarks: PnP goes on, no restart. Without that,
    every step is a keyframe with no landmark to add, and the window restarts again and
    again (9 restarts, 0.2 m off at the end)."""
    rng = np.random.default_rng(11)
    points = _world_points(rng, 300)
    late = rng.random(len(points)) < 0.3  # the tracks that stay in view
    direction = rng.normal(size=(len(points), 2))
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    for i, t_us, T_rel, ids, uv, z in _event_camera_steps(points, 90, rng, 0.2):  # noqa: B007 (the last T_rel is checked)
        if i < 30:
            uv = uv + late[ids, None] * direction[ids] * 0.5 * i  # 0.5 px per step
        if i == 44:
            retired = odo._retired_tracks & set(ids[late[ids]].tolist())
            assert len(retired) > 0.8 * late[ids].sum()
        if i >= 45:  # the others leave the view
            ids, uv, z = ids[late[ids]], uv[late[ids]], z[late[ids]]

        def depth_fn(mask, z=z):
            return z[mask], 0.01 * z[mask]

        pose = odo.process(t_us, "ev", ids, uv, depth_fn)
        if i > 46:
            assert pose.source in ("pnp", "keyframe") and pose.num_inliers > 50, (i, pose)
    assert odo.counts.resets == 0
    assert not odo._retired_tracks & set(ids.tolist())  # they got landmarks again
    assert np.linalg.norm(pose.T_world_body[:3, 3] - T_rel[:3, 3]) < 0.05


def test_a_restart_after_lost_tracking_forgets_the_velocity():
    """Nothing tracked: PnP fails five times in a row and the window restarts at the last
    extrapolated pose; the steps after it, with nothing to localise against, stay there instead
    of running on at the velocity from before the loss."""
    rng = np.random.default_rng(4)
    points = _world_points(rng, 300)
    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    after = []
    for i, t_us, _, ids, uv, z in _event_camera_steps(points, 40, rng, 0.3):
        if i >= 20:
            ids, uv, z = np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0)

        def depth_fn(mask, z=z):
            return z[mask], 0.01 * z[mask]

        pose = odo.process(t_us, "ev", ids, uv, depth_fn)
        if odo.counts.resets:
            after.append(pose.T_world_body[:3, 3])
    assert odo.counts.resets == 1 and len(after) >= 10
    np.testing.assert_allclose(after, np.broadcast_to(after[0], (len(after), 3)), atol=1e-9)


def test_failures_past_the_listed_ones_are_still_counted():
    """run.json lists the first MAX_LISTED_FAILURES failures (bounded on long sequences), and
    counts all of them."""
    from evvo.backend.odometry import MAX_LISTED_FAILURES

    odo = Odometry({"ev": PinholeCamera(K, np.eye(4))}, BackendConfig())
    for i in range(MAX_LISTED_FAILURES + 5):
        odo._fail(i, "pnp", "too few inliers")
    odo._fail(MAX_LISTED_FAILURES + 5, "restart", "lost")
    assert len(odo.failures) == MAX_LISTED_FAILURES
    assert odo.failures_by_kind == {"pnp": MAX_LISTED_FAILURES + 5, "restart": 1}
