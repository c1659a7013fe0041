"""The run recorder service (flipper-recorder)."""
