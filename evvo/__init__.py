"""evvo: stereo visual odometry with an event camera beside a frame camera."""

__version__ = "0.1.0"
