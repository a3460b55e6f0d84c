"""Policies with the benchmark's action interface: the scripted privileged expert (``scripted``) and a trained
teacher (``teacher``); the student comes with its issue."""
