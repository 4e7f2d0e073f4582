"""tacimag: touch-informed robot manipulation without a tactile sensor at deployment."""

__version__ = "0.1.0"
