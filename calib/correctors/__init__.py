"""Transitional: the correctors moved into a package (next commit splits them)."""
from calib.correctors.state import *  # noqa: F403
