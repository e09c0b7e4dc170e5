"""``gsrc-mav --help`` and every ``COMMAND --help`` answer without importing torch (seconds on a loaded machine)."""

import json
import subprocess
import sys

from gsrc_mav.cli.commands.bench import BENCHMARKS
from gsrc_mav.cli.main import COMMAND_MODULES

# One fresh interpreter runs every --help in turn and reports, after each, whether torch has been imported; the
# first that imports it is the one named.
PROBE = """
import contextlib, io, json, sys
from gsrc_mav.cli.main import main
report = []
for argv in json.loads(sys.argv[1]):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            code = main(argv)
        except SystemExit as e:
            code = e.code
    report.append({"argv": argv, "code": code, "printed": len(out.getvalue()), "torch": "torch" in sys.modules})
print(json.dumps(report))
"""


def help_commands() -> list[list[str]]:
    commands = [["--help"]] + [[m.rsplit(".", 1)[1], "--help"] for m in COMMAND_MODULES]
    return commands + [["bench", name, "--help"] for name in BENCHMARKS]


def test_every_help_prints_usage_without_importing_torch():
    commands = help_commands()
    assert ["train", "--help"] in commands and ["bench", "train", "--help"] in commands
    proc = subprocess.run([sys.executable, "-c", PROBE, json.dumps(commands)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert [r["argv"] for r in report] == commands
    for r in report:
        assert r["code"] == 0 and r["printed"] > 100, r
        assert not r["torch"], f"gsrc-mav {' '.join(r['argv'])} imported torch"


def test_train_help_still_lists_every_dqn_hyper_parameter():
    import dataclasses

    from gsrc_mav.rl.config import DqnConfig

    proc = subprocess.run([sys.executable, "-m", "gsrc_mav", "train", "--help"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0
    for f in dataclasses.fields(DqnConfig):
        assert "--" + f.name.replace("_", "-") in proc.stdout
