"""``recorder dataset`` and ``recorder.dataset``: manifest, versions, tags, verify, cache, lineage API."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
from support import make_recording, one_line_error

from handreplay.common.errors import InputError
from handreplay.formats.recording_io import write_recording
from handreplay.recorder.cli import main
from handreplay.recorder.dataset import (
    Dataset,
    Entry,
    check_membership,
    claimed_version,
    find_dataset,
    manifest_text,
    parse_manifest,
    sha256_file,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp("sources")
    paths = []
    for i in range(3):
        path = folder / f"r{i}.mcap"
        write_recording(path, make_recording(12 + i, seed=i), annotations=False)
        paths.append(path)
    return paths


@pytest.fixture()
def folder(tmp_path: Path, sources: list[Path]) -> Path:
    root = tmp_path / "data"
    (root / "sub").mkdir(parents=True)
    shutil.copy(sources[0], root / "a.mcap")
    shutil.copy(sources[1], root / "sub" / "b.mcap")
    (root / "notes.txt").write_text("not a recording")
    (root / "priors.npz").write_bytes(b"PK not part of the manifest")
    (root / ".hidden.mcap").write_bytes(b"hidden files are left out")
    return root


def _run(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_commit_status_log_tag_diff_verify(folder: Path, sources: list[Path],
                                           capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(capsys, "dataset", "status", "--root", folder)
    assert rc == 0 and "no version yet" in out
    assert [line.split()[1] for line in out.splitlines() if line.startswith("added:")] == ["a.mcap", "sub/b.mcap"]
    rc, out, _ = _run(capsys, "dataset", "commit", "--root", folder, "-m", "first")
    assert rc == 0 and out.startswith("committed version ")
    first = Dataset(folder).head()
    assert first is not None and out.split()[2] == first
    assert _run(capsys, "dataset", "tag", "v1", "--root", folder)[0] == 0
    rc, out, _ = _run(capsys, "dataset", "status", "--root", folder)
    assert "no changes since version" in out and "(tag v1)" in out
    # add, change, remove, move
    shutil.copy(sources[2], folder / "c.mcap")
    shutil.copy(sources[2], folder / "sub" / "b.mcap")
    (folder / "a.mcap").rename(folder / "sub" / "a2.mcap")
    rc, out, _ = _run(capsys, "dataset", "status", "--root", folder, "--json")
    changes = json.loads(out)["changes"]
    assert [e["path"] for e in changes["added"]] == ["c.mcap"]
    assert [(c["old"]["path"], c["new"]["path"]) for c in changes["moved"]] == [("a.mcap", "sub/a2.mcap")]
    assert [c["new"]["path"] for c in changes["changed"]] == ["sub/b.mcap"]
    rc, out, _ = _run(capsys, "dataset", "verify", "--root", folder)
    assert rc == 1
    assert "MISSING  a.mcap" in out and "CHANGED  sub/b.mcap" in out and "FAILED" in out
    rc, out, _ = _run(capsys, "dataset", "commit", "--root", folder, "-m", "second")
    second = Dataset(folder).head()
    assert rc == 0 and second != first
    assert Dataset(folder).version(second).parent == first  # type: ignore[arg-type]
    rc, out, _ = _run(capsys, "dataset", "log", "--root", folder, "--json")
    assert [v["id"] for v in json.loads(out)["versions"]] == [second, first]
    assert json.loads(out)["versions"][1]["tags"] == ["v1"]
    rc, out, _ = _run(capsys, "dataset", "diff", "v1", "HEAD", "--root", folder)
    assert rc == 0 and "added:    c.mcap" in out and "moved:    a.mcap -> sub/a2.mcap" in out
    rc, out, _ = _run(capsys, "dataset", "diff", first[:8], "--root", folder)  # type: ignore[index]
    assert rc == 0 and "-> folder: 3 change(s)" in out
    rc, out, _ = _run(capsys, "dataset", "verify", "--root", folder)
    assert rc == 0 and out.startswith("OK: ")
    rc, out, _ = _run(capsys, "dataset", "verify", "v1", "--root", folder)
    assert rc == 1


def test_versions_are_content_addressed_and_checked(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(capsys, "dataset", "commit", "--root", folder, "-m", "first")[0] == 0
    dataset = Dataset(folder)
    head = dataset.head()
    assert head is not None
    record = dataset.store / "versions" / f"{head}.json"
    assert hashlib.sha256(record.read_bytes()).hexdigest() == head
    body = json.loads(record.read_text())
    assert body["parent"] is None and body["message"] == "first" and body["files"] == 2
    manifest = dataset.store / "manifests" / f"{body['manifest']}.tsv"
    assert manifest.read_text() == (dataset.store / "manifest.tsv").read_text()
    # a store that was edited by hand is refused, with one line naming the file
    record.write_text(record.read_text().replace("first", "forged"))
    rc, _, _ = _run(capsys, "dataset", "log", "--root", folder)
    assert rc == 2
    rc = main(["dataset", "verify", "--root", str(folder)])
    err = one_line_error(capsys)
    assert rc == 2 and "corrupt dataset store" in err and record.name in err


def test_same_files_and_commit_time_give_the_same_id(tmp_path: Path, sources: list[Path],
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    ids = []
    for name in ("x", "y"):
        root = tmp_path / name
        root.mkdir()
        shutil.copy(sources[0], root / "a.mcap")
        dataset = Dataset(root)
        ids.append(dataset.commit("same", dataset.scan()).id)
    assert ids[0] == ids[1]
    assert Dataset(tmp_path / "x").version(ids[0]).time == "2023-11-14T22:13:20Z"


def test_manifest_is_sorted_text_and_round_trips_odd_names() -> None:
    entries = [
        Entry("z/last.mcap", "a" * 64, 10, 3, "s1", "synthetic", 1, ("pinch",)),
        Entry("tab\there\\and\nnewline.mcap", "b" * 64, 20, 4, "sub\tject", "dexycb", 1, ("a,b", "c\"d")),
        Entry("a.mcap", "c" * 64, 30, 5, "", "", 1, ()),
    ]
    text = manifest_text(entries)
    lines = [line for line in text.splitlines() if not line.startswith("#")]
    assert len(lines) == 3 and all(line.count("\t") == 7 for line in lines)
    assert [line.split("\t")[0] for line in lines] == sorted(line.split("\t")[0] for line in lines)
    assert parse_manifest(text) == {e.path: e for e in entries}
    with pytest.raises(InputError, match="line 6 is not a manifest line"):
        parse_manifest(text + "only\ttwo\n")


def test_status_uses_the_cache_verify_never_does(folder: Path) -> None:
    dataset = Dataset(folder)
    dataset.commit("first", dataset.scan())
    assert dataset.scan().hashed_bytes == 0  # nothing re-read: sizes and mtimes match the cache
    # same size, same mtime, other bytes: the cache cannot see it, verify must
    target = folder / "a.mcap"
    st = target.stat()
    data = bytearray(target.read_bytes())
    data[100] ^= 0xFF
    target.write_bytes(bytes(data))
    os.utime(target, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert dataset.scan().hashed_bytes == 0
    result = dataset.verify()
    assert not result.passed and [p for p, _ in result.changed] == ["a.mcap"]
    assert result.hashed_bytes == sum(p.stat().st_size for p in (folder / "a.mcap", folder / "sub" / "b.mcap"))
    (dataset.store / "cache.tsv").write_text("garbage\tline\n")
    assert dataset.scan().hashed_bytes > 0  # a bad cache is no cache


def test_unreadable_recordings_block_a_commit_until_ignored(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (folder / "runs").mkdir()
    (folder / "runs" / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 50)
    rc, out, _ = _run(capsys, "dataset", "status", "--root", folder)
    assert rc == 0 and "unreadable: runs/broken.mcap: " in out
    rc = main(["dataset", "commit", "--root", str(folder), "-m", "x"])
    err = one_line_error(capsys)
    assert rc == 2 and "runs/broken.mcap: not a readable recording" in err and ".handreplay/ignore" in err
    assert not (folder / ".handreplay" / "HEAD").exists()
    (folder / ".handreplay").mkdir(exist_ok=True)
    (folder / ".handreplay" / "ignore").write_text("# run outputs\nruns/*\n")
    assert _run(capsys, "dataset", "commit", "--root", str(folder), "-m", "x")[0] == 0
    rc = main(["dataset", "commit", "--root", str(folder), "-m", "again"])
    assert rc == 2 and "nothing to commit" in one_line_error(capsys)
    for argv in (["dataset", "commit", "--root", str(folder / "nope"), "-m", "x"],
                 ["dataset", "diff", "nosuchtag", "--root", str(folder)],
                 ["dataset", "tag", "HEAD~3", "--root", str(folder)],
                 ["dataset", "tag", "v1", "HEAD~1", "--root", str(folder)]):
        assert main(argv) == 2, argv
        one_line_error(capsys)


def test_tags_move_only_with_force(folder: Path, sources: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    dataset = Dataset(folder)
    first = dataset.commit("first", dataset.scan()).id
    dataset.tag("v1", first)
    shutil.copy(sources[2], folder / "c.mcap")
    second = dataset.commit("second", dataset.scan()).id
    rc = main(["dataset", "tag", "v1", "--root", str(folder)])
    assert rc == 2 and "exists already" in one_line_error(capsys)
    assert dataset.tags() == {"v1": first}
    assert _run(capsys, "dataset", "tag", "v1", "--force", "--root", folder)[0] == 0
    assert dataset.tags() == {"v1": second} and dataset.resolve("HEAD~1") == first
    rc, out, _ = _run(capsys, "dataset", "tag", "--root", folder)
    assert out.split() == ["v1", second]


def test_lineage_api(folder: Path, sources: list[Path], tmp_path: Path) -> None:
    assert claimed_version(sources[0]) is None and find_dataset(sources[0]) is None
    assert check_membership(sources[0]) == (None, True)
    dataset = Dataset(folder)
    version = dataset.commit("first", dataset.scan())
    dataset.tag("v1", version.id)
    recording = folder / "sub" / "b.mcap"
    assert find_dataset(recording).root == folder  # type: ignore[union-attr]
    ref = claimed_version(recording)
    assert ref == {"root": str(folder), "version": version.id, "tag": "v1", "path": "sub/b.mcap",
                   "sha256_expected": sha256_file(recording)}
    assert check_membership(recording) == (ref, True)
    shutil.copy(sources[2], recording)
    assert check_membership(recording) == (ref, False)
    assert check_membership(recording, sha256=ref["sha256_expected"]) == (ref, True)
    shutil.copy(sources[2], folder / "new.mcap")
    assert claimed_version(folder / "new.mcap") == {"root": str(folder), "version": None, "tag": None,
                                                     "path": "new.mcap", "sha256_expected": None}


def test_bundled_recordings_are_a_committed_dataset(capsys: pytest.CaptureFixture[str]) -> None:
    """recordings/ is versioned: its manifest matches the files, and the bundled priors name that version."""
    from handreplay.formats.priors_file import load_priors

    rc, out, _ = _run(capsys, "dataset", "verify", "--root", ROOT / "recordings", "--json")
    result = json.loads(out)
    assert rc == 0 and result["passed"] and result["ok"] == 7, out
    head = Dataset(ROOT / "recordings").head()
    training = load_priors(ROOT / "recordings" / "priors.npz").training
    assert {t["dataset"]["version"] for t in training} == {head}
    assert sorted(t["dataset"]["path"] for t in training) == [f"train/synth-s{i:02d}.mcap" for i in range(6)]


def test_training_records_the_dataset_version_and_warns_on_changed_files(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from handreplay.formats.priors_file import load_priors
    from handreplay.replay.cli import main as replay_main

    root = tmp_path / "set"
    shutil.copytree(ROOT / "recordings" / "train", root / "train")
    dataset = Dataset(root)
    version = dataset.commit("train set", dataset.scan())
    changed = root / "train" / "synth-s03.mcap"
    rec = make_recording(12)
    write_recording(changed, dataclasses.replace(rec, labels=None, phase=None,
                                                 info=dataclasses.replace(rec.info, executions=[])), overwrite=True)
    out = tmp_path / "p.npz"
    rc = replay_main(["train", str(root / "train"), "--out", str(out), "--components", "2", "--code-version", "x"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert f"{changed} has changed since dataset version {version.id[:12]}" in err
    by_name = {t["name"]: t["dataset"] for t in load_priors(out).training}
    assert by_name.pop("synth-s03.mcap") is None
    assert by_name == {f"synth-s{i:02d}.mcap": {"version": version.id, "path": f"train/synth-s{i:02d}.mcap"}
                       for i in (0, 1, 2, 4, 5)}


DATA = Path(os.environ.get("HANDREPLAY_DATA", ROOT.parent / "shared" / "data"))


@pytest.mark.realdata
def test_dataset_of_imported_dexycb_recordings(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if not (DATA / "dexycb-grasps").is_dir():
        pytest.skip("no DexYCB data (set HANDREPLAY_DATA)")
    root = tmp_path / "dexycb"
    assert main(["import", "joints", str(DATA / "dexycb-grasps"), "--out", str(root), "--limit", "4"]) == 0
    assert _run(capsys, "dataset", "commit", "--root", root, "-m", "4 DexYCB grasps")[0] == 0
    entries = Dataset(root).manifest(Dataset(root).head())
    assert len(entries) == 4 and {e.source for e in entries.values()} == {"dexycb"}
    assert all(e.frames > 0 and len(e.actions) == 1 for e in entries.values())
    rc, out, _ = _run(capsys, "dataset", "verify", "--root", root)
    assert rc == 0 and "4 of 4 recordings match" in out
