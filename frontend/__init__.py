"""Frontend: features, the learned event/frame tracker, disparity and landmarks (evvo.frontend)."""
