"""Logs stay byte-identical for the same recipe and seed.

``tests/reference/reference_logs.json`` holds the SHA-256 of logs recorded with the code as it
was before the campaign layer was introduced (every controller, the NC/PC/IL/TL/GE channels, the
``/field`` topic, one field dataset); this test records the same missions with the current code,
in a fresh process with one BLAS thread, and compares the bytes. When a change of the log bytes
is intended (a schema version, a new configuration key), regenerate the reference with
``OPENBLAS_NUM_THREADS=1 python tests/reference/make_reference_logs.py --write`` and say why in
the commit.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "tests" / "reference" / "reference_logs.json"

_SCRIPT = """
import json, sys
from pathlib import Path
sys.path.insert(0, {ref!r})
from make_reference_logs import record_all
print(json.dumps(record_all(Path({tmp!r}))))
"""


def test_logs_are_byte_identical_to_the_reference(tmp_path: Path) -> None:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    code = _SCRIPT.format(ref=str(REFERENCE.parent), tmp=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    want = json.loads(REFERENCE.read_text())["sha256"]
    assert set(got) == set(want)
    for name in want:
        assert got[name] == want[name], f"{name}: log bytes changed"
