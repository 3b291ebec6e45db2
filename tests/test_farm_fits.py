"""Batch scan fitting (`fit-scan --folder`) and its OpenJD bundle: listing, indexing, idempotency and bad input,
with a fake fit in place of the real one (a real fit takes half a minute), and `openjd check` / `openjd.model`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sdvae_addon.cli import main
from sdvae_addon.errors import InputFileError
from sdvae_addon.fit import batch

ROOT = Path(__file__).resolve().parent.parent
TEMPLATE = ROOT / "farm" / "openjd" / "sdvae-fit-scans" / "template.yaml"


def _folder(tmp_path: Path, names=("b.ply", "a.obj", "c.stl")) -> Path:
    d = tmp_path / "scans"
    d.mkdir()
    for n in names:
        (d / n).write_text(f"scan {n}")
    (d / "notes.txt").write_text("not a scan")
    (d / "a.landmarks.json").write_text("[]")
    (d / "sub").mkdir()
    (d / "sub" / "z.obj").write_text("in a subfolder")
    return d


class FakeFit:
    """Writes two files per input the way write_fit does; fails on the inputs named in `fail`."""

    def __init__(self, fail=()):
        self.calls: list[tuple[str, str | None, dict]] = []
        self.fail = set(fail)

    def __call__(self, scan: Path, landmarks, out_dir: Path, options: dict) -> dict:
        self.calls.append((scan.name, landmarks.name if landmarks else None, dict(options)))
        if scan.name in self.fail:
            raise RuntimeError(f"fake failure on {scan.name}")
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "detailed.obj").write_text(f"mesh of {scan.read_text()}")
        (out_dir / "report.json").write_text(json.dumps({"input": scan.name}))
        return {"mesh": out_dir / "detailed.obj", "report": out_dir / "report.json"}


def test_list_scans_sorted_by_name_without_subfolders(tmp_path):
    d = _folder(tmp_path, names=("b.ply", "a.obj", "C.GLB", "d.gltf", "e.off", "f.stl"))
    assert [p.name for p in batch.list_scans(d)] == ["C.GLB", "a.obj", "b.ply", "d.gltf", "e.off", "f.stl"]
    assert batch.landmarks_for(d / "a.obj") == d / "a.landmarks.json" and batch.landmarks_for(d / "b.ply") is None


def test_list_scans_errors(tmp_path):
    with pytest.raises(InputFileError, match="scan folder not found"):
        batch.list_scans(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("x")
    with pytest.raises(InputFileError, match="holds no scans"):
        batch.list_scans(tmp_path / "empty")
    d = _folder(tmp_path, names=("a.obj", "a.ply"))
    with pytest.raises(InputFileError, match="share the name 'a'"):
        batch.list_scans(d)
    (d / "a.ply").unlink()
    (d / "summaries.obj").write_text("x")
    with pytest.raises(InputFileError, match="where the summaries go"):
        batch.list_scans(d)


def test_select(tmp_path):
    scans = batch.list_scans(_folder(tmp_path))
    assert batch.select(scans, None) == [0, 1, 2] and batch.select(scans, 2) == [2]
    for bad in (3, -1):
        with pytest.raises(InputFileError, match=r"out of range.*3 scan\(s\), indices 0-2.*Indices=0-2"):
            batch.select(scans, bad)


def test_run_folder_all_then_idempotent(tmp_path):
    d, out = _folder(tmp_path), tmp_path / "out"
    fake = FakeFit()
    s = batch.run_folder(d, out, options={"units": "mm"}, fit_one=fake)
    assert [c[0] for c in fake.calls] == ["a.obj", "b.ply", "c.stl"]
    assert fake.calls[0][1] == "a.landmarks.json" and fake.calls[1][1] is None
    assert [e["index"] for e in s["done"]] == [0, 1, 2] and not s["skipped"] and not s["failed"]
    for stem in ("a", "b", "c"):
        done = json.loads((out / stem / batch.DONE).read_text())
        assert done["input_sha256"] == batch.sha256_file(next(d.glob(f"{stem}.*[!n]")))
        assert set(done["files"]) == {"detailed.obj", "report.json"}
    assert json.loads((out / "summaries" / "fit_all.json").read_text())["inputs"] == 3

    fake2 = FakeFit()
    s = batch.run_folder(d, out, options={"units": "mm"}, fit_one=fake2)
    assert not fake2.calls and [e["index"] for e in s["skipped"]] == [0, 1, 2]

    # a changed input, a damaged output, a missing marker, changed options: redone; the rest skipped
    (d / "a.obj").write_text("a rescanned")
    (out / "b" / "detailed.obj").write_text("truncated")
    s = batch.run_folder(d, out, options={"units": "mm"}, fit_one=fake2)
    assert [c[0] for c in fake2.calls] == ["a.obj", "b.ply"] and [e["index"] for e in s["skipped"]] == [2]
    (out / "c" / batch.DONE).unlink()
    fake3 = FakeFit()
    batch.run_folder(d, out, index=2, options={"units": "mm"}, fit_one=fake3)
    assert [c[0] for c in fake3.calls] == ["c.stl"]
    batch.run_folder(d, out, index=0, options={"units": "cm"}, fit_one=fake3)
    assert [c[0] for c in fake3.calls] == ["c.stl", "a.obj"]
    batch.run_folder(d, out, index=0, options={"units": "cm"}, fit_one=fake3, force=True)
    assert len(fake3.calls) == 3
    assert (out / "summaries" / "fit_0000.json").is_file() and (out / "summaries" / "fit_0002.json").is_file()


def test_one_failure_does_not_stop_the_others(tmp_path):
    d, out = _folder(tmp_path), tmp_path / "out"
    fake = FakeFit(fail={"b.ply"})
    s = batch.run_folder(d, out, fit_one=fake)
    assert [c[0] for c in fake.calls] == ["a.obj", "b.ply", "c.stl"]
    assert [e["index"] for e in s["done"]] == [0, 2]
    assert s["failed"] == [{"index": 1, "input": "b.ply", "out": str(out / "b"), "error": "RuntimeError: fake "
                            "failure on b.ply"}]  # fmt: skip
    assert not (out / "b" / batch.DONE).exists()
    fake2 = FakeFit()  # the rerun redoes only the failed one
    batch.run_folder(d, out, fit_one=fake2)
    assert [c[0] for c in fake2.calls] == ["b.ply"]


def test_cli_folder_exit_codes_and_summary(tmp_path, monkeypatch, capsys):
    d, out = _folder(tmp_path), tmp_path / "out"
    fake = FakeFit(fail={"c.stl"})
    monkeypatch.setattr(batch, "fit_scan_file", fake)
    assert main(["fit-scan", "--folder", str(d), "--out", str(out), "--index", "1", "--units", "cm", "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["selected"] == [1] and s["done"][0]["input"] == "b.ply"
    options = {"units": "cm", "iterations": None, "checkpoint": "default", "denoise": True}
    assert fake.calls == [("b.ply", None, options)]
    assert main(["fit-scan", "--folder", str(d), "--out", str(out), "--all", "--units", "cm"]) == 1
    assert [c[0] for c in fake.calls] == ["b.ply", "a.obj", "c.stl"]  # b skipped (verified), c failed
    assert (out / "a" / batch.DONE).is_file() and not (out / "c" / batch.DONE).exists()
    capsys.readouterr()
    assert main(["fit-scan", "--folder", str(d), "--list"]) == 0
    assert capsys.readouterr().out.splitlines() == ["0\ta.obj", "1\tb.ply", "2\tc.stl"]


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--folder", "{d}", "--out", "{o}", "--index", "3"], "out of range"),
        (["--folder", "{e}", "--out", "{o}"], "holds no scans"),
        (["--folder", "{t}/missing", "--out", "{o}"], "scan folder not found"),
        (["--folder", "{d}", "--out", "{o}", "--index", "0", "--all"], "not both"),
        (["--folder", "{d}", "--out", "{o}", "--landmarks", "x.json"], "landmarks.json"),
        (["--folder", "{d}"], "needs --out"),
        (["{d}/a.obj", "--folder", "{d}", "--out", "{o}"], "not both"),
        (["{d}/a.obj", "--out", "{o}", "--index", "0"], "--index belong"),
        (["{d}/a.obj", "--out", "{o}", "--all"], "--all belong"),
        (["--out", "{o}"], "needs a SCAN file, or --folder"),
        (["{d}/a.obj"], "needs --out"),
    ],
)
def test_cli_bad_input(tmp_path, monkeypatch, capsys, argv, message):
    d = _folder(tmp_path)
    (tmp_path / "empty").mkdir()
    fake = FakeFit()
    monkeypatch.setattr(batch, "fit_scan_file", fake)
    o = tmp_path / "out"
    args = [a.format(d=d, e=tmp_path / "empty", t=tmp_path, o=o) for a in argv]
    assert main(["fit-scan", *args]) == 2
    assert message in capsys.readouterr().err and not fake.calls and not o.exists()


def test_cli_unwritable_output(tmp_path, monkeypatch, capsys):
    d = _folder(tmp_path)
    (tmp_path / "file").write_text("a file, not a folder")
    monkeypatch.setattr(batch, "fit_scan_file", FakeFit())
    assert main(["fit-scan", "--folder", str(d), "--out", str(tmp_path / "file" / "out")]) == 2
    assert "cannot write to the output folder" in capsys.readouterr().err


def test_cli_negative_index_refused_at_parsing(tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["fit-scan", "--folder", str(tmp_path), "--out", str(tmp_path / "o"), "--index", "-1"])
    assert e.value.code == 2


def test_openjd_check_validates_the_bundle(capsys):
    """`openjd check`, in this process (openjd.cli.main is the `openjd` command's entry point; a failure exits 1)."""
    cli = pytest.importorskip("openjd.cli", reason="openjd-cli not installed")
    cli.main(["check", str(TEMPLATE)])
    out = capsys.readouterr()
    assert "passes validation" in out.out, out.out + out.err


def _openjd_tasks(values: dict) -> list[int]:
    import yaml
    from openjd.model import StepParameterSpaceIterator, create_job, decode_job_template, preprocess_job_parameters

    t = decode_job_template(template=yaml.safe_load(TEMPLATE.read_text()))
    params = preprocess_job_parameters(
        job_template=t, job_parameter_values={"SdvaeRoot": "/farm", **values}, job_template_dir=TEMPLATE.parent,
        current_working_dir=ROOT,
    )  # fmt: skip
    job = create_job(job_template=t, job_parameter_values=params)
    return [ps["Index"].value for ps in StepParameterSpaceIterator(space=job.steps[0].parameterSpace)]


def test_openjd_lists_one_task_per_input(tmp_path):
    pytest.importorskip("openjd.model")
    d = _folder(tmp_path, names=[f"s{i:02d}.ply" for i in range(7)])
    scans = batch.list_scans(d)
    tasks = _openjd_tasks({"ScanFolder": str(d), "OutputDir": str(tmp_path / "o"), "Indices": f"0-{len(scans) - 1}"})
    assert [int(i) for i in tasks] == list(range(len(scans)))
    assert [batch.select(scans, int(i)) for i in tasks] == [[i] for i in range(7)]  # each a valid --index, once
    assert [int(i) for i in _openjd_tasks({"Indices": "2-4"})] == [2, 3, 4]
    assert [int(i) for i in _openjd_tasks({"Indices": "0,3,5"})] == [0, 3, 5]


def test_bundle_runs_the_cli_per_index():
    text = TEMPLATE.read_text()
    assert '--index "{{Task.Param.Index}}"' in text and "-m sdvae_addon fit-scan" in text


_FAKE_MAIN = """
import json, os, sys
sys.path.insert(0, os.getcwd())  # as `python -m` does: the template runs it in SdvaeRoot
from sdvae_addon.fit import batch
from sdvae_addon.cli import main

def fake(scan, landmarks, out_dir, options):
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "report.json").write_text(json.dumps({"input": scan.name, "options": options}))
    return {"report": out_dir / "report.json"}

batch.fit_scan_file = fake
assert sys.argv[1:3] == ["-m", "sdvae_addon"], sys.argv
sys.exit(main(sys.argv[3:]))
"""


def test_openjd_run_one_task_per_scan(tmp_path):
    """`openjd run` of the bundle locally, a fake fit behind the real CLI (the `Python` parameter runs a wrapper):
    three tasks, each input's outputs once, the options passed through."""
    pytest.importorskip("openjd.cli", reason="openjd-cli not installed")
    d, out = _folder(tmp_path), tmp_path / "fits"
    (tmp_path / "fake_main.py").write_text(_FAKE_MAIN)
    py = tmp_path / "fakepy"
    py.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{tmp_path / "fake_main.py"}" "$@"\n')
    py.chmod(0o755)
    params = {"ScanFolder": d, "OutputDir": out, "Indices": "0-2", "Units": "mm", "Iterations": 5,
              "SdvaeRoot": ROOT, "Python": py}  # fmt: skip
    cmd = [sys.executable, "-m", "openjd", "run", str(TEMPLATE)]
    cmd += [a for k, v in params.items() for a in ("-p", f"{k}={v}")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    for stem, name in (("a", "a.obj"), ("b", "b.ply"), ("c", "c.stl")):
        rep = json.loads((out / stem / "report.json").read_text())
        assert rep == {"input": name, "options": {"units": "mm", "iterations": 5, "checkpoint": "default",
                                                  "denoise": True}}  # fmt: skip
        assert (out / stem / batch.DONE).is_file()
    assert sorted(p.name for p in (out / "summaries").iterdir()) == ["fit_0000.json", "fit_0001.json", "fit_0002.json"]
