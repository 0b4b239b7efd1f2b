"""``replay lineage``: run -> priors -> training recordings -> dataset version, with code versions."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from mcap.writer import Writer
from support import one_line_error

from handreplay.common.hashing import sha256_file
from handreplay.recorder.dataset import Dataset
from handreplay.replay.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _complete(**fields: object) -> dict[str, object]:
    """A lineage record with every field schemas/RUNS.md requires (``replay lineage`` checks them as every
    reader of runs does), ``fields`` replacing the defaults."""
    lineage: dict[str, object] = {
        "format": "handreplay.run", "format_version": 1, "run_id": "ab" * 16, "tracker": "pf", "seed": 0,
        "frames": [0, 0], "settings": {}, "occlusion": {"spec": ""}, "code_version": {},
        "input": {"path": "missing.mcap", "sha256": "0" * 64}, "priors": None, "timings": False,
    }
    return {**lineage, **fields}


def _run_file(path: Path, lineage: dict[str, object], *, truncate: bool = False) -> Path:
    """A run-like MCAP: the ``handreplay.run`` metadata record and a few messages of another topic."""
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=256)
        writer.start(profile="", library="test")
        writer.add_metadata("handreplay.run", {"lineage": json.dumps(_complete(**lineage))})
        channel = writer.register_channel("/run/estimate", "json", writer.register_schema("x", "", b""))
        for i in range(50):
            writer.add_message(channel, log_time=i, publish_time=i, data=b"{}" * 20)
        writer.finish()
    if truncate:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A committed dataset of the bundled training recordings, priors trained on it, and a recording."""
    root = tmp_path_factory.mktemp("lineage") / "data"
    shutil.copytree(ROOT / "recordings" / "train", root / "train")
    shutil.copy(ROOT / "recordings" / "demo.mcap", root / "demo.mcap")
    dataset = Dataset(root)
    version = dataset.commit("samples", dataset.scan())
    dataset.tag("v1", version.id)
    priors = root / "priors.npz"
    assert main(["train", str(root / "train"), "--out", str(priors), "--components", "2",
                 "--code-version", "9.9"]) == 0
    return {"root": root, "priors": priors, "recording": root / "demo.mcap", "version": Path(version.id)}


def _lineage(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str]:
    rc = main(["lineage", *map(str, argv)])
    return rc, capsys.readouterr().out


def test_run_to_priors_to_recordings_to_dataset(world: dict[str, Path], tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    version = str(world["version"])
    run = _run_file(tmp_path / "run.mcap", {
        "run_id": "ab" * 16, "tracker": "pf", "seed": 3, "frames": [0, 806], "code_version": {"handreplay": "0.2.0", "git_commit": "c0ffee"},
        "input": {"path": str(world["recording"]), "sha256": sha256_file(world["recording"]),
                  "dataset": {"root": str(world["root"]), "version": version, "tag": "v1", "path": "demo.mcap",
                              "sha256_expected": sha256_file(world["recording"])}},
        "priors": {"path": str(world["priors"]), "sha256": sha256_file(world["priors"])},
    })
    rc, out = _lineage(capsys, run, "--json")
    chain = json.loads(out)
    assert rc == 0 and chain["kind"] == "run" and chain["code_version"]["git_commit"] == "c0ffee"
    assert chain["input"]["status"] == "ok" and chain["input"]["dataset"]["found"]
    assert chain["input"]["dataset"]["tags"] == ["v1"] and chain["input"]["code_version"]["generator"] == "recorder.synth"
    priors = chain["priors"]
    assert priors["status"] == "ok" and priors["code_version"] == {"handreplay": "9.9"}
    assert len(priors["training"]) == 6 and all(t["status"] == "ok" for t in priors["training"])
    assert [d["version"] for d in priors["datasets"]] == [version] and priors["datasets"][0]["message"] == "samples"
    rc, text = _lineage(capsys, run)
    assert rc == 0
    for expected in ("run " + str(run), "code: git_commit c0ffee, handreplay 0.2.0", "priors " + str(world["priors"]),
                     "code: handreplay 9.9", "training recordings: 6", f"dataset version {version}", "'samples'"):
        assert expected in text, expected
    # the chain still reads from a run cut off mid-write (its metadata comes first)
    cut = _run_file(tmp_path / "cut.mcap", {"run_id": "cd" * 16, "tracker": "lm"}, truncate=True)
    rc, text = _lineage(capsys, cut)
    assert rc == 0 and "run id cdcdcdcdcdcd, tracker lm" in text


def test_changed_and_missing_files_are_named(world: dict[str, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    copy = tmp_path / "demo.mcap"
    shutil.copy(world["recording"], copy)
    run = _run_file(tmp_path / "run.mcap", {
        "input": {"path": str(copy), "sha256": "0" * 64, "dataset": None},
        "priors": {"path": str(tmp_path / "gone.npz"), "sha256": "1" * 64}, "code_version": {"handreplay": "x"}})
    chain = json.loads(_lineage(capsys, run, "--json")[1])
    assert chain["input"]["status"] == "changed" and chain["priors"]["status"] == "missing"
    assert chain["input"]["dataset"] is None


def test_priors_and_recordings_on_their_own(world: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    rc, out = _lineage(capsys, world["recording"], "--json")
    chain = json.loads(out)
    assert rc == 0 and chain["kind"] == "recording"
    assert chain["dataset"]["version"] == str(world["version"]) and chain["dataset"]["matches"] is True
    rc, out = _lineage(capsys, ROOT / "recordings" / "priors.npz", "--json")
    bundled = json.loads(out)
    head = Dataset(ROOT / "recordings").head()
    assert rc == 0 and [d["version"] for d in bundled["datasets"]] == [head] and bundled["datasets"][0]["found"]


def test_files_that_are_no_lineage_give_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        writer = Writer(f)
        writer.start()
        writer.finish()
    (tmp_path / "text.txt").write_text("hello")
    for path in (other, tmp_path / "text.txt", tmp_path / "missing.mcap", tmp_path):
        assert main(["lineage", str(path)]) == 2
        one_line_error(capsys)
    # a run, even one cut off mid-write, whose lineage breaks schemas/RUNS.md: refused as every reader does
    cut = _run_file(tmp_path / "cut.mcap", {"frames": "many", "input": {"path": "x.mcap"}}, truncate=True)
    assert main(["lineage", str(cut)]) == 2
    assert "cut.mcap" in one_line_error(capsys)


def test_training_files_beside_priors_outside_a_dataset_are_found(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    # Issue 27 item 4: priors a user trained from files outside any dataset listed every file [unknown].
    train = tmp_path / "mysynth"
    train.mkdir()
    for name in ("synth-s00.mcap", "synth-s01.mcap", "synth-s02.mcap"):
        shutil.copy(ROOT / "recordings" / "train" / name, train / name)
    priors = tmp_path / "priors.npz"
    assert main(["train", str(train), "--out", str(priors), "--components", "2"]) == 0
    (train / "synth-s02.mcap").write_bytes((train / "synth-s02.mcap").read_bytes()[:-1] + b"\x00")  # edited since
    capsys.readouterr()
    rc, out = _lineage(capsys, priors, "--json")
    status = {item["name"]: item["status"] for item in json.loads(out)["training"]}
    assert rc == 0 and status == {"synth-s00.mcap": "ok", "synth-s01.mcap": "ok", "synth-s02.mcap": "changed"}
