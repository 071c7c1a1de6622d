"""lapsight: real-time 3D tracking of laparoscopy box-trainer instruments from one camera."""

__version__ = "0.1.0"
