"""Backend: PnP and the gtsam fixed-lag smoother (evvo.backend)."""
