import numpy as np

from evvo.backend.geometry import project_pinhole, se3_exp, transform_points
from evvo.backend.smoother import PinholeCamera
from evvo.backend.step_poses import (
    MAX_INTERPOLATED_GAP_US,
    BetweenFrames,
    HeldStep,
    StepPose,
    localise_held,
    pose_jump,
)
from evvo.config import BackendConfig
from evvo.sequence.calib import invert_se3

K = np.array([[200.0, 0, 160], [0, 200.0, 100], [0, 0, 1]])


def _pose(t_us: int, x_m: float, source: str = "pnp") -> StepPose:
    T = np.eye(4)
    T[0, 3] = x_m
    return StepPose(t_us, T, source, 10, 10, False)


def test_steps_between_frames_wait_and_land_on_the_line_between_the_frame_poses():
    frames = BetweenFrames(weight=0.0)
    assert frames.add(_pose(0, 0.0), between=False)[0].t_us == 0
    # the event steps' own estimates are off the line: x 0.5 and -0.3 instead of 0.25 / 0.5
    assert frames.add(_pose(10_000, 0.5), between=True) == []
    assert frames.add(_pose(20_000, -0.3), between=True) == []
    out = frames.add(_pose(40_000, 1.0), between=False)
    assert [p.t_us for p in out] == [10_000, 20_000, 40_000]
    assert np.allclose([p.T_world_body[0, 3] for p in out], [0.25, 0.5, 1.0])
    assert frames.interpolated == 2
    # a step with no frame after it comes out at the end, as estimated
    frames.add(_pose(50_000, 7.0), between=True)
    assert [p.T_world_body[0, 3] for p in frames.release()] == [7.0]
    assert frames.release() == []


def test_between_frames_weight_and_gaps():
    """Weight 1 keeps the steps' own estimates (only later); None gives each pose out at once;
    frame poses further apart than MAX_INTERPOLATED_GAP_US leave the steps as estimated."""
    for weight, x_m in ((1.0, 0.8), (0.5, 0.65)):  # the line gives 0.5 at 10 ms
        frames = BetweenFrames(weight=weight)
        frames.add(_pose(0, 0.0), between=False)
        frames.add(_pose(10_000, 0.8), between=True)
        out = frames.add(_pose(20_000, 1.0), between=False)
        assert np.isclose(out[0].T_world_body[0, 3], x_m), weight
    at_once = BetweenFrames(weight=None)
    assert [p.t_us for p in at_once.add(_pose(10_000, 0.5), between=True)] == [10_000]
    gap = BetweenFrames(weight=0.0)
    gap.add(_pose(0, 0.0), between=False)
    gap.add(_pose(10_000, 0.5), between=True)
    out = gap.add(_pose(MAX_INTERPOLATED_GAP_US + 1, 1.0), between=False)
    assert out[0].T_world_body[0, 3] == 0.5 and gap.interpolated == 0


def test_held_steps_are_localised_back_from_the_keyframe():
    """Steps before the first map, 10 ms apart, the camera moving 2 cm per step along x: PnP
    against the map's points, fused with a loose prior at the successor's pose, recovers each
    pose to within a quarter of the step (the prior holds the directions PnP barely sees, x
    against yaw); a step that sees too few of them keeps its successor's pose."""
    rng = np.random.default_rng(0)
    cam = PinholeCamera(K, np.eye(4))
    p_world = np.column_stack(
        [rng.uniform(-4, 4, 80), rng.uniform(-2, 2, 80), rng.uniform(1.5, 10, 80)]
    )
    ids = np.arange(80)
    truth = {
        t: se3_exp(np.array([0, 0, 0, 0.02 * i, 0, 0])) for i, t in enumerate((0, 10_000, 20_000))
    }
    held = []
    for t, T in truth.items():
        uv, _ = project_pinhole(K, transform_points(invert_se3(T), p_world))
        seen = ids if t != 10_000 else ids[:3]  # the middle step sees 3 tracks: too few for PnP
        held.append(HeldStep(_pose(t, 0.0, "predicted"), "ev", seen, uv[seen]))
    T_keyframe = se3_exp(np.array([0, 0, 0, 0.06, 0, 0]))
    poses = localise_held(
        held, dict(enumerate(p_world)), 30_000, T_keyframe, {"ev": cam}, BackendConfig()
    )
    assert [p.t_us for p in poses] == [0, 10_000, 20_000]
    assert [p.source for p in poses] == ["pnp", "predicted", "pnp"]

    def off_m(pose: StepPose, T: np.ndarray) -> float:
        return float(np.linalg.norm(pose.T_world_body[:3, 3] - T[:3, 3]))

    assert off_m(poses[2], truth[20_000]) < 5e-3  # 2 cm from the keyframe it was guessed from
    assert np.allclose(poses[1].T_world_body, poses[2].T_world_body)  # copied
    assert off_m(poses[0], truth[0]) < 5e-3


def test_pose_jump_names_a_pose_too_far_from_the_prediction():
    config = BackendConfig()
    near = se3_exp(np.array([0, 0, 0, 0.5 * config.max_jump_m, 0, 0]))
    far = se3_exp(np.array([0, 0, 0, 2.0 * config.max_jump_m, 0, 0]))
    assert pose_jump(near, np.eye(4), config) == ""
    assert "from the motion prediction" in pose_jump(far, np.eye(4), config)
