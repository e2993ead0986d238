"""Helpers of the tests that a fit leaves a kernel alone (with the ``no_fit`` fixture of
``tests/conftest.py``)."""

from __future__ import annotations


def kernel_state(kernel) -> dict:
    """A copy of a kernel's parameters and buffers, to compare with after a call."""
    return {name: value.clone() for name, value in kernel.state_dict().items()}
