"""Temporal fusion: a multi-view non-rigid tracker (:mod:`reconstruct.temporal.tracker`) and the methods built on
it (sliding-window fusion). Pure: no rig imports. See docs/temporal.md."""
