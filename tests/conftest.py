"""The order the test files start in: those marked `long_file` (a minute or more of live sessions, real
processes or CPU each, even alone on the machine) first, the others as collected. tools/test.sh runs the files
in parallel (pytest-xdist, whole files per worker, handed out in collection order): a long file met last would
keep one worker busy after the others ran out of files."""
import pytest


def pytest_collection_modifyitems(items: list) -> None:
    items.sort(key=lambda item: item.get_closest_marker("long_file") is None)   # stable: each group keeps its order


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "long_file: the test's file is among the longest; it starts first")
