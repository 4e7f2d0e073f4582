"""The training of this folder's run (no CLI flag for image_size existed when it ran)."""
from tacimag.policy.config import PolicyConfig
from tacimag.policy.train import train_policy

config = PolicyConfig.preset("quick", "vision", steps=4000, seed=0, batch_size=32,
                             checkpoint_every=500, val_every=500,
                             cameras=("rgb_wrist", "rgb_front"),
                             state_keys=("ee_pos", "ee_target_pos"), image_size=(96, 96))
train_policy("/work/exp3/usb-200.zarr", "/work/exp3/usb200-2cam-noquat-96", config)
