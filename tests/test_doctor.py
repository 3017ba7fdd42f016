"""``iloco doctor`` and the optional parts: each gap named with the command that mends it."""

from __future__ import annotations

import json
import socket

import pytest
from packaging.requirements import Requirement
from typer.testing import CliRunner

from iloco import doctor
from iloco.cli import app
from iloco.optional import EXTRAS, MissingPart, explain, require

runner = CliRunner()


def _rows(result: dict, section: str) -> dict[str, dict]:
    return {r["name"]: r for r in result["checks"] if r["section"] == section}


def test_doctor_json_on_this_machine_names_every_dependency_inside_its_bounds():
    result = runner.invoke(app, ["doctor", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["ok"] is True
    deps = _rows(report, "dependency")
    # The package's own requirements, pydantic and packaging included (both imported by iloco).
    for name in ("numpy", "gtsam", "opencv-python-headless", "pydantic", "packaging", "av"):
        assert deps[name]["status"] == "ok", deps[name]
    extras = _rows(report, "extra")
    assert set(extras) == set(EXTRAS)
    assert extras["viewer"]["status"] == "ok"  # the test extra installs rerun-sdk
    network = _rows(report, "network")
    assert {"port 25005", "port 13005", "LAN addresses"} <= set(network)


def test_doctor_names_a_missing_shared_library_with_its_apt_line(monkeypatch):
    def without_libusb(soname: str) -> bool:
        return soname != "libusb-1.0.so.0"

    monkeypatch.setattr(doctor, "load_shared_library", without_libusb)
    monkeypatch.setattr(doctor.diagnose, "__defaults__", (without_libusb,))
    result = runner.invoke(app, ["doctor", "--json"])
    report = json.loads(result.output)
    libs = _rows(report, "system library")
    assert libs["libusb-1.0.so.0"]["detail"].startswith("not found")
    assert libs["libusb-1.0.so.0"]["fix"] == "sudo apt-get install -y libusb-1.0-0"
    assert libs["libGL.so.1"]["fix"] == ""  # what loads is not reported as missing
    assert report["ok"] is True  # the dense extra is optional: the main job still runs


def test_all_missing_libraries_of_an_extra_in_one_apt_line():
    rows = doctor.extra_checks(load_library=lambda soname: False, version_of=lambda d: None)
    combined = [r for r in rows if r.name == "all for dense"]
    assert combined[0].fix == (
        "sudo apt-get install -y libgl1 libegl1 libx11-6 libusb-1.0-0 libgomp1"
    )


def test_a_dependency_outside_its_bounds_or_missing_fails_the_doctor():
    reqs = [Requirement("numpy>=1.26,<2.5"), Requirement("gtsam>=4.2,<4.4")]
    versions = {"numpy": "3.0.0", "gtsam": None}
    rows = {r.name: r for r in doctor.dependency_checks(reqs, versions.get)}
    assert rows["numpy"].status == doctor.MISSING and rows["numpy"].required
    assert "outside the tested bounds" in rows["numpy"].detail
    assert rows["numpy"].fix == "pip install 'numpy<2.5,>=1.26'"
    assert rows["gtsam"].status == doctor.MISSING and "not installed" in rows["gtsam"].detail


def test_an_extra_outside_its_bounds_is_a_warning_not_a_failure():
    reqs = [Requirement('rerun-sdk>=0.47,<0.48; extra == "viewer"')]
    rows = doctor.dependency_checks(reqs, {"rerun-sdk": "0.49.0"}.get)
    assert rows[0].status == doctor.WARN and not rows[0].required
    assert rows[0].section == "extra viewer"


def test_a_requirement_for_another_platform_is_not_checked_here():
    """The dense extra takes open3d-cpu on Linux x86_64 and open3d elsewhere: only this
    platform's one is checked, never the other as a missing required dependency."""
    here = 'extra == "dense" and sys_platform == "linux" and platform_machine == "x86_64"'
    there = 'extra == "dense" and (sys_platform != "linux" or platform_machine != "x86_64")'
    reqs = [Requirement(f"open3d-cpu>=0.20,<0.21; {here}"), Requirement(f"open3d>=0.20; {there}")]
    rows = doctor.dependency_checks(reqs, {"open3d-cpu": "0.20.0"}.get)
    import platform
    import sys

    if sys.platform == "linux" and platform.machine() == "x86_64":
        assert [(r.name, r.status) for r in rows] == [("open3d-cpu", doctor.OK)]
    assert not any(r.required for r in rows)


def test_the_doctor_fails_when_a_required_dependency_is_missing(monkeypatch):
    real = doctor._installed_version
    monkeypatch.setattr(doctor, "_installed_version", lambda d: None if d == "gtsam" else real(d))
    monkeypatch.setattr(doctor.dependency_checks, "__defaults__", (None, doctor._installed_version))
    result = runner.invoke(app, ["doctor", "--json"])
    assert result.exit_code == 1
    gtsam = _rows(json.loads(result.output), "dependency")["gtsam"]
    assert gtsam["status"] == "missing" and gtsam["fix"]


def test_a_taken_phone_port_is_reported():
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        s.listen()
        port = s.getsockname()[1]
        rows = {r.name: r for r in doctor.network_checks(ports=(port,))}
    assert rows[f"port {port}"].status == doctor.WARN
    assert "in use" in rows[f"port {port}"].detail


def test_a_missing_system_library_names_the_apt_line():
    err = OSError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
    message = explain(EXTRAS["dense"], err)
    assert "libusb-1.0.so.0" in message
    assert "sudo apt-get install -y libusb-1.0-0" in message


def _pretend_missing(monkeypatch, module: str) -> None:
    """``module`` fails to import where iloco.optional imports the extras."""
    import iloco.optional

    real = iloco.optional.importlib.import_module

    def without(name: str, *args):
        if name == module:
            raise ModuleNotFoundError(f"No module named {module!r}", name=module)
        return real(name, *args)

    monkeypatch.setattr(iloco.optional.importlib, "import_module", without)


def test_a_missing_extra_names_the_pip_line(monkeypatch):
    _pretend_missing(monkeypatch, "rerun")
    with pytest.raises(MissingPart, match=r"pip install 'iloco\[viewer\]'"):
        require("viewer", "--viewer")
    assert require("publish").__name__ == "foxglove"  # what is installed still loads


def test_the_cli_reports_a_missing_extra_without_a_traceback(monkeypatch, capsys):
    import typer

    import iloco.viz.rerun_sink as rerun_sink
    from iloco import cli

    def missing(*args, **kwargs):
        raise MissingPart("--viewer needs rerun-sdk: pip install 'iloco[viewer]'")

    monkeypatch.setattr(rerun_sink, "_require_rerun", missing)
    make_sinks = cli._sink_factory("web", [])  # what run, serve and demo call
    with pytest.raises(typer.Exit) as exit_info:
        make_sinks()
    assert exit_info.value.exit_code == 2
    err = capsys.readouterr().err
    assert "pip install 'iloco[viewer]'" in err and "Traceback" not in err


@pytest.mark.parametrize("command", [["run", "sim:room-loop"], ["demo"], ["serve"]])
def test_mesh_without_the_dense_extra_fails_before_any_work(monkeypatch, tmp_path, command):
    _pretend_missing(monkeypatch, "open3d")
    result = runner.invoke(app, [*command, "--mesh", "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert "pip install 'iloco[dense]'" in result.output
    assert not (tmp_path / "out").exists()  # nothing ran


def test_serve_refuses_a_missing_extra_before_any_phone_connects(monkeypatch, capsys):
    """serve makes its sinks per phone session, on the runner's thread: the check is up front."""
    import typer

    from iloco import cli

    _pretend_missing(monkeypatch, "foxglove")
    with pytest.raises(typer.Exit):
        cli._sink_factory(None, ["jsonl,foxglove"])
    assert "pip install 'iloco[publish]'" in capsys.readouterr().err


def test_every_package_iloco_imports_is_a_declared_dependency():
    """An import that only arrives because another package needs it today (pydantic did, via
    typer) breaks the day that package stops needing it."""
    import ast
    import importlib.metadata as metadata
    import sys
    from pathlib import Path

    import iloco

    imported = set()
    for path in Path(iloco.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
    third_party = imported - set(sys.stdlib_module_names) - {"iloco"}
    declared = {Requirement(r).name.lower() for r in metadata.requires("iloco") or []}
    providers = metadata.packages_distributions()
    undeclared = {
        module: providers.get(module)
        for module in third_party
        if not {d.lower() for d in providers.get(module, [])} & declared
    }
    assert not undeclared, f"imported but not declared in pyproject.toml: {undeclared}"
    assert {"pydantic", "packaging"} <= declared


def test_an_output_host_this_computer_does_not_have_fails_up_front(capsys):
    import typer

    from iloco import cli

    with pytest.raises(typer.Exit) as exit_info:
        cli._sink_factory(None, ["jsonl"], "203.0.113.7")  # TEST-NET-3: no local interface
    assert exit_info.value.exit_code == 2
    assert "--output-host 203.0.113.7: cannot listen there" in capsys.readouterr().err
    assert cli._sink_factory(None, ["jsonl"], "127.0.0.1") is not None
