"""An example third-party avatarbench method package."""
