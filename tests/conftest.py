"""Test-run ordering for the parallel run (pytest-xdist, ``--dist loadfile``).

The suite runs on ``-n auto`` workers with whole files as the unit of work (pyproject's
``addopts``), so a file's module fixtures — the double gyre's 25-member ensemble, the
projections — are built once, on one worker. Files are handed out in collection order
(``--no-loadscope-reorder``); this hook moves the files that hold ``slow``-marked tests (the
ensemble and its identification, the real-browser viewer render: minutes each) to the front,
so they start at once on different workers instead of ending the run on one of them while the
others wait. Within a file the order is unchanged; without xdist (``-n 0``) only the order of
the files changes.
"""

from __future__ import annotations

import pytest

__all__: list[str] = []


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    slow_files = {item.path for item in items if item.get_closest_marker("slow") is not None}
    # a stable sort: the slow files first, each file's tests in their own order
    items.sort(key=lambda item: item.path not in slow_files)
