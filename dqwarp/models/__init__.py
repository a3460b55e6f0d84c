"""Torch networks plugged into rsl-rl by class_name."""
