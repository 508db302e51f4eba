"""nolo: video navigation from one walk-through video (Navigate Only Look Once)."""

__version__ = "0.1.0"
