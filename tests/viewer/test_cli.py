"""`builders serve` options (viewer.cli)."""

from __future__ import annotations


def test_serve_cli_refuses_a_results_path_that_is_not_a_folder(demo_build, tmp_path):
    from tests.helpers import run_cli

    proc = run_cli("serve", "--out", str(demo_build.parent), "--results", str(tmp_path / "none"), check=False)
    assert proc.returncode == 2 and "--results" in proc.stderr and "not a folder" in proc.stderr


def test_missing_serve_extra_names_the_module_and_the_extra(monkeypatch):
    import sys

    from viewer import missing_extra

    assert missing_extra() is None  # the test environment has the serve extra
    monkeypatch.setitem(sys.modules, "jinja2", None)  # as if it were not installed
    got = missing_extra()
    assert got.startswith("builders serve needs the serve extra (module 'jinja2' is not importable") and \
        got.endswith("install it with: pip install 'slotmim-data[serve]'")


def test_allowed_hosts_for_the_bound_address():
    from viewer import allowed_hosts_for

    for everywhere in ("0.0.0.0", "::", ""):
        assert allowed_hosts_for(everywhere, 8000) is None  # bound to all interfaces: any Host header
    assert allowed_hosts_for("::1", 8000) == ["127.0.0.1", "[::1]", "localhost"]
    assert allowed_hosts_for("box.lan", 8000) == ["127.0.0.1", "[::1]", "box.lan", "localhost"]
