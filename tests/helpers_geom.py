"""Test helpers of the geometry area: where the Shelf/Campus fixtures are."""
import os

import pytest

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CANDIDATES = [os.environ.get("EDGEPOSE_SHELF_CAMPUS", ""),
               os.path.join(_REPO, "..", "shared", "data", "mmpose-shelf-campus"),
               "/work/shared/data/mmpose-shelf-campus"]
DATA = next((os.path.abspath(p) for p in _CANDIDATES if p and os.path.isdir(p)), "")
needs_data = pytest.mark.skipif(not DATA, reason="Shelf/Campus fixtures not found: set EDGEPOSE_SHELF_CAMPUS "
                                "to the folder shared/data/mmpose-shelf-campus")
