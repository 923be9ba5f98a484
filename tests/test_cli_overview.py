"""``intertrack`` / ``intertrack --help``: the overview lists every command, once, and answers
without importing torch."""

from __future__ import annotations

import subprocess
import sys

from intertrack.cli.commands import COMMANDS
from intertrack.cli.main import main
from intertrack.cli.overview import GROUPS


def test_overview_lists_every_command_once(capsys):
    listed = [c for g in GROUPS.values() for c in g]
    assert sorted(listed) == sorted(COMMANDS), "a command is missing from (or unknown to) cli/overview.py"
    assert len(listed) == len(set(listed))
    for args in ([], ["--help"], ["-h"]):
        assert main(args) == 0
        out = capsys.readouterr().out
        assert all(c in out for c in COMMANDS)


def test_overview_does_not_import_torch():
    code = "import sys; from intertrack.cli.main import main; main(['--help']); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "False"
