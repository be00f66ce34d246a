"""tactile-studio: touch-based control with deep predictive models (deep tactile MPC)."""

__version__ = "0.1.0"
