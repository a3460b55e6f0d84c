"""Policies with the benchmark's action interface (the scripted privileged expert; learned ones come with the
teacher and student issues)."""
