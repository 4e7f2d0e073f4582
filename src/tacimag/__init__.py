"""tacimag: touch-informed robot manipulation without a tactile sensor at deployment."""

from tacimag.registration import register_envs

__version__ = "0.1.0"

register_envs()  # the gymnasium ids tacimag/<Task>-v0 (see tacimag.registration)
