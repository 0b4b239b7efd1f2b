"""Tracing a file's lineage: what produced a run, a priors file or a recording, step by step (``replay lineage``).

The chain is run -> priors -> training recordings -> dataset version, with the code
version at each step. Files named by the chain are re-hashed where they can be found
(a run's input and priors by their recorded paths, training recordings through their
dataset) and reported ``ok``, ``changed`` or ``missing``; ``verify=False`` skips that.
A damaged run or recording still gives its lineage: its metadata is read in the MCAP
layer's salvaging mode (``common.mcap_file.read_metadata``). A run's lineage record itself, and its
run id, are built when it runs (``replay/run_lineage.py``).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import handreplay.schemas as S
from handreplay.common import json_limits
from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.common.inputs import open_input
from handreplay.common.mcap_file import MAGIC, read_metadata
from handreplay.common.npz import ZIP_MAGIC
from handreplay.formats.priors_file import load_priors
from handreplay.formats.run_file import check_lineage
from handreplay.recorder.dataset import Dataset, check_membership, find_dataset, outside_reason


def lineage_of(path: str | os.PathLike[str], *, verify: bool = True) -> dict[str, Any]:
    """The lineage chain of a run, priors or recording file as a JSON-able dict."""
    path = Path(path)
    magic = _magic(path)
    if magic == ZIP_MAGIC:
        return _Tracer(verify).priors(path, None)
    if magic != MAGIC:
        raise InputError("not a run, priors or recording file (neither MCAP nor .npz)", path)
    metadata = read_metadata(path, salvage=True)
    tracer = _Tracer(verify)
    if S.METADATA_RUN in metadata:
        return tracer.run(path, metadata[S.METADATA_RUN])
    if S.METADATA_RECORDING in metadata:
        return tracer.recording(path, None, None, metadata)
    raise InputError(f"an MCAP file without {S.METADATA_RUN} or {S.METADATA_RECORDING} metadata: "
                     "not a handreplay run or recording", path)


def _magic(path: Path) -> bytes:
    with open_input(path, "run, priors or recording file") as f:
        try:
            head = f.read(8)
        except OSError as error:
            raise InputError(f"cannot read: {error.strerror}", path) from None
    return head if head == MAGIC else head[:4]


class _Tracer:
    """Follows the chain, finding datasets near the files it visits."""

    def __init__(self, verify: bool) -> None:
        self.verify = verify
        self.roots: list[Path] = []
        cwd = find_dataset(Path.cwd())
        if cwd is not None:
            self.roots.append(cwd.root)

    def _near(self, path: Path) -> None:
        dataset = find_dataset(path) if path.parent.is_dir() else None
        if dataset is not None and dataset.root not in self.roots:
            self.roots.insert(0, dataset.root)

    def _status(self, path: Path, recorded: str | None) -> tuple[str, str | None]:
        if not path.is_file():
            return "missing", None
        if not self.verify:
            return "unchecked", None
        now = sha256_file(path)
        return ("ok" if recorded is None or now == recorded else "changed"), now

    def run(self, path: Path, record: dict[str, str]) -> dict[str, Any]:
        lineage = json_limits.loads(record.get("lineage", ""), f"the {S.METADATA_RUN} metadata's lineage", path)
        # The checker every other reader of runs uses: a lineage that lacks a field or holds the wrong type
        # would otherwise be printed as a chain of "None"s with exit 0, as if that were what made the run.
        check_lineage(lineage, path)
        source: dict[str, Any] = lineage["input"]
        priors = lineage["priors"]
        dataset = source.get("dataset")
        if dataset and isinstance(dataset.get("root"), str):
            self.roots.insert(0, Path(dataset["root"]))
        node: dict[str, Any] = {
            "kind": "run",
            "path": str(path),
            "run_id": lineage["run_id"],
            "tracker": lineage["tracker"],
            "seed": lineage["seed"],
            "frames": lineage["frames"],
            "occlusion": lineage["occlusion"],
            "code_version": lineage["code_version"],
            "input": self.recording(self._resolve(source["path"], path, source.get("resolved_path"),
                                                  _in_dataset(dataset)),
                                    source["sha256"], dataset, None),
            "priors": self.priors(self._resolve(priors["path"], path), priors["sha256"]) if priors else None,
        }
        return node

    def _resolve(self, recorded: object, beside: Path, *fallbacks: object) -> Path:
        """A recorded path as given (relative to the current directory), else beside the file that names it,
        else the first of ``fallbacks`` (e.g. the resolved path, or dataset root + path) that exists."""
        path = Path(str(recorded))
        if path.is_absolute() or path.exists():
            return path
        candidates = [beside.parent / path] + [Path(str(f)) for f in fallbacks if f]
        return next((c for c in candidates if c.exists()), path)

    def recording(self, path: Path, recorded_sha: str | None, dataset: dict[str, Any] | None,
                  metadata: dict[str, dict[str, str]] | None) -> dict[str, Any]:
        status, now = self._status(path, recorded_sha)
        node: dict[str, Any] = {"kind": "recording", "path": str(path), "sha256": recorded_sha or now,
                                "status": status}
        if metadata is None and path.is_file():
            try:
                metadata = read_metadata(path, salvage=True)
            except InputError:
                metadata = None
        node["code_version"] = _recording_code(metadata)
        if dataset is None and path.is_file():
            ref, matches = check_membership(path, now) if self.verify else (None, True)
            if ref is not None:
                dataset = {k: ref[k] for k in ("root", "version", "tag", "path")}
                dataset["matches"] = matches
        node["dataset"] = self._version(dataset) if dataset else None
        return node

    def priors(self, path: Path, recorded_sha: str | None) -> dict[str, Any]:
        status, now = self._status(path, recorded_sha)
        node: dict[str, Any] = {"kind": "priors", "path": str(path), "sha256": recorded_sha or now, "status": status}
        if status == "missing":
            node.update(code_version=None, settings=None, training=[], datasets=[])
            return node
        self._near(path)
        priors = load_priors(path)
        training = []
        versions: dict[str, dict[str, Any]] = {}
        for entry in priors.training:
            dataset = entry.get("dataset") if isinstance(entry.get("dataset"), dict) else None
            item: dict[str, Any] = {"name": entry.get("name"), "sha256": entry.get("sha256"),
                                    "subject": entry.get("subject"), "dataset": dataset, "status": "unknown"}
            if dataset and isinstance(dataset.get("version"), str):
                version_id = dataset["version"]
                if version_id not in versions:
                    versions[version_id] = self._version({"version": version_id})
                root = versions[version_id].get("root")
                if root is not None and isinstance(dataset.get("path"), str):
                    if outside_reason(dataset["path"]) is not None:  # never hash a file outside the dataset
                        item["status"] = "refused: path outside the dataset"
                    else:
                        item["status"], _ = self._status(Path(root) / dataset["path"], entry.get("sha256"))
            if item["status"] == "unknown" and isinstance(entry.get("name"), str):
                self._beside(item, path, entry["name"], entry.get("sha256"))
            training.append(item)
        node.update(code_version=priors.code_version, settings=priors.settings, actions=sorted(priors.actions),
                    training=training, datasets=list(versions.values()))
        return node

    def _beside(self, item: dict[str, Any], priors: Path, name: str, recorded: object) -> None:
        """A training recording outside any dataset, found by its name where a user keeps it: beside the
        priors file, one folder down from it (``replay train mysynth/ --out priors.npz``) or in the current
        directory; the file whose bytes the priors recorded wins over one that only shares the name."""
        if Path(name).name != name:  # a recorded name is a file name, never a path to follow
            return
        candidates = [priors.parent / name, *sorted(priors.parent.glob(f"*/{name}")), Path.cwd() / name]
        found = []
        for candidate in dict.fromkeys(c.resolve() for c in candidates if c.is_file()):
            status, _ = self._status(candidate, recorded if isinstance(recorded, str) else None)
            found.append((status != "ok", candidate, status))
        if found:
            _, where, item["status"] = min(found)
            item["path"] = str(where)

    def _version(self, claim: dict[str, Any]) -> dict[str, Any]:
        """A dataset version's record, from the first known dataset that holds it."""
        version_id = claim.get("version")
        node = dict(claim)
        node.update(found=False, message=None, time=None, files=None, tags=[])
        if not isinstance(version_id, str):
            return node
        roots = ([Path(claim["root"])] if isinstance(claim.get("root"), str) else []) + self.roots
        for root in roots:
            if not (root / ".handreplay" / "versions" / f"{version_id}.json").is_file():
                continue
            dataset = Dataset(root)
            version = dataset.version(version_id)
            node.update(root=str(dataset.root), found=True, message=version.message, time=version.time,
                        files=version.files, tags=dataset.tags_of(version_id),
                        head=dataset.head() == version_id)
            return node
        return node


def _recording_code(metadata: dict[str, dict[str, str]] | None) -> dict[str, Any] | None:
    """What wrote a recording: its generator's name and version (``handreplay.generator``)."""
    if metadata is None:
        return None
    try:
        generator = json_limits.loads(metadata.get(S.METADATA_GENERATOR, {}).get("json", "{}"), "generator", None)
    except InputError:
        generator = {}
    if not isinstance(generator, dict):
        generator = {}
    sequence = metadata.get(S.METADATA_SEQUENCE, {})
    return {"generator": generator.get("name"), "generator_version": generator.get("version"),
            "source": sequence.get("source"), "schema_version": metadata.get(S.METADATA_RECORDING, {}).get("schema_version")}


# --- text -----------------------------------------------------------------------------------


def _code(version: object) -> str:
    if not isinstance(version, dict) or not version:
        return "unknown"
    return ", ".join(f"{k} {v}" for k, v in sorted(version.items()) if v is not None) or "unknown"


def _sha(value: object) -> str:
    return str(value)[:12] if value else "?"


def _dataset_line(node: dict[str, Any] | None) -> str:
    if not node:
        return "no dataset"
    if not node.get("version"):
        return f"in dataset {node.get('root')} as {node.get('path')}, but in no committed version"
    where = f" ({node['root']})" if node.get("root") else ""
    tags = f" tags {', '.join(node['tags'])}" if node.get("tags") else ""
    text = f"dataset version {node['version']}{where}{tags}"
    if node.get("found"):
        text += f": {node['files']} recordings, {node['time']}, {node['message']!r}"
    else:
        text += ": (its dataset store was not found here)"
    if node.get("matches") is False:
        text += "; the file has CHANGED since that version"
    return text


def format_chain(node: dict[str, Any], indent: str = "") -> Iterator[str]:
    """The chain as indented text."""
    kind = node["kind"]
    if kind == "run":
        yield f"{indent}run {node['path']}  (run id {_sha(node['run_id'])}, tracker {node['tracker']}, " \
              f"seed {node['seed']}, frames {node['frames']})"
        yield f"{indent}  code: {_code(node['code_version'])}"
        yield f"{indent}  input:"
        yield from format_chain(node["input"], indent + "    ")
        yield f"{indent}  priors:" + ("" if node["priors"] else " none")
        if node["priors"]:
            yield from format_chain(node["priors"], indent + "    ")
    elif kind == "priors":
        yield f"{indent}priors {node['path']}  sha256 {_sha(node['sha256'])}  [{node['status']}]"
        if node["status"] == "missing":
            return
        yield f"{indent}  code: {_code(node['code_version'])}"
        yield f"{indent}  actions: {', '.join(node['actions'])}"
        yield f"{indent}  training recordings: {len(node['training'])}"
        for item in node["training"]:
            dataset = item["dataset"]
            where = (f"dataset {_sha(dataset.get('version'))}: {dataset.get('path')}" if dataset
                     else f"no dataset, {item['path']}" if item.get("path") else "no dataset")
            yield f"{indent}    {_sha(item['sha256'])}  {item['name']}  ({where})  [{item['status']}]"
        for version in node["datasets"]:
            yield f"{indent}  {_dataset_line(version)}"
    else:
        yield f"{indent}recording {node['path']}  sha256 {_sha(node['sha256'])}  [{node['status']}]"
        yield f"{indent}  code: {_code(node['code_version'])}"
        yield f"{indent}  {_dataset_line(node['dataset'])}"


def _in_dataset(dataset: dict[str, Any] | None) -> Path | None:
    """Where a recording's dataset claim puts it (root / path), when the claim names both."""
    if dataset and isinstance(dataset.get("root"), str) and isinstance(dataset.get("path"), str) \
            and outside_reason(dataset["path"]) is None:
        return Path(dataset["root"]) / dataset["path"]
    return None
