"""`rotpend CMD --help` parses options without loading the numerical stack the command runs on."""

from __future__ import annotations

import json
import subprocess
import sys

from twin.cli import COMMANDS

# python-control, scipy.signal and matplotlib take 0.3-1.5 s each to import; a command loads them
# when it runs, never to print its options.
HEAVY = ("control", "scipy.signal", "scipy.optimize", "scipy.integrate", "matplotlib", "mujoco.sysid")

_PROBE = """
import contextlib, io, json, sys
from twin.cli import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    try:
        main([sys.argv[1], "--help"])
    except SystemExit as exit:
        code = exit.code
heavy = json.loads(sys.argv[2])
print(json.dumps({"code": code, "usage": out.getvalue().startswith("usage: rotpend " + sys.argv[1]),
                  "loaded": sorted(m for m in heavy if m in sys.modules)}))
"""


def test_every_command_help_leaves_the_heavy_modules_unloaded():
    results = {}
    for command in COMMANDS:
        out = subprocess.run([sys.executable, "-c", _PROBE, command, json.dumps(HEAVY)],
                             capture_output=True, text=True, check=True)  # fmt: skip
        results[command] = json.loads(out.stdout)
    assert len(results) == 12
    assert {"identify", "diagnose", "add-effect", "improve", "demo"} <= set(results)
    assert results == {name: {"code": 0, "usage": True, "loaded": []} for name in COMMANDS}
