"""`builders serve` options (viewer.cli)."""

from __future__ import annotations


def test_serve_cli_refuses_a_results_path_that_is_not_a_folder(demo_build, tmp_path):
    from tests.helpers import run_cli

    proc = run_cli("serve", "--out", str(demo_build.parent), "--results", str(tmp_path / "none"), check=False)
    assert proc.returncode == 2 and "--results" in proc.stderr and "not a folder" in proc.stderr
