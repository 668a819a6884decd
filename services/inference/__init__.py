"""The inference service. Importing any of its modules fills the model-kind table first
(kinds.py), so every part reads the same registry."""

from services.inference import kinds as _kinds  # noqa: F401  (registers the model kinds)
