import subprocess
import sys

from evloc_jax import cli


def test_help_lists_available_commands(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    assert "usage: evloc" in out
    assert "info" in out


def test_info_prints_versions(capsys):
    assert cli.main(["info"]) == 0
    out = capsys.readouterr().out
    assert "evloc-jax" in out and "jax" in out and "devices" in out


def test_module_entry_point_runs():
    res = subprocess.run([sys.executable, "-m", "evloc_jax", "--help"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "usage: evloc" in res.stdout
