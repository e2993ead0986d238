"""The application layer: the ``bpg`` command line and the demos and reproductions it runs.

This is the only code that wires ``bq``, ``policies`` and ``tasks`` together; it stays thin.
"""
