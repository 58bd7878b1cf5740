"""The batched launcher's resume markers as pure functions of a job folder (no Hydra, no jax):
a marker written after the job's files makes the folder complete for that key only, and only
while every file it vouches for is unchanged; unmark drops it and a killed writer's temp files.

Cost: about 1 s (one fresh Python: the plugin modules' import set).
"""

import json
import os

import pytest

from calm_jax.io.files import METRICS_FILE, write_atomic
from hydra_plugins.calm_batched_launcher import markers

KEY = '{"seed": 0, "world": {"name": "gap"}}'
CODE = {"version": "0.1.0", "sources_sha256": "ab" * 32}
METRICS = {"world": "gap", "robot": "r0", "seed": 0, "min_true_h": 0.25, "certificate": []}


def _job(d, records: bool = False) -> dict:
    """A completed job's files in d (what calm_jax.cli.app.run_job writes); -> its metrics."""
    write_atomic(d / METRICS_FILE, (json.dumps(METRICS, indent=2) + "\n").encode())
    if records:
        write_atomic(d / markers.RECORDS_FILE, b"PK\x03\x04 not really an npz")
    return METRICS


def test_marker_round_trips(tmp_path):
    m = _job(tmp_path)
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) is None  # no marker
    path = markers.mark_complete(tmp_path, KEY, job=3, overrides="robot=r0 seed=0", code=CODE)
    assert path == tmp_path / markers.MARKER_FILE
    marker = json.loads(path.read_text())
    assert marker == {"job_key_sha256": markers.sha256(KEY), "code": CODE,
                      "files": {METRICS_FILE: markers.sha256((tmp_path / METRICS_FILE)
                                                             .read_bytes())},
                      "job": 3, "overrides": "robot=r0 seed=0"}
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) == m
    # a job that records needs its records.npz vouched for too
    assert markers.stored_metrics(tmp_path, KEY, record=True, code=CODE) is None


def test_marker_vouches_for_records(tmp_path):
    m = _job(tmp_path, records=True)
    markers.mark_complete(tmp_path, KEY, job=0, overrides="", code=CODE)
    files = json.loads((tmp_path / markers.MARKER_FILE).read_text())["files"]
    assert set(files) == {METRICS_FILE, markers.RECORDS_FILE}
    assert markers.stored_metrics(tmp_path, KEY, record=True, code=CODE) == m
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) == m
    (tmp_path / markers.RECORDS_FILE).write_bytes(b"changed")
    assert markers.stored_metrics(tmp_path, KEY, record=True, code=CODE) is None
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) is None  # file changed


def test_no_marker_without_metrics(tmp_path):
    """A task function that wrote no metrics.json (not calm_jax.cli.app's): nothing to resume."""
    assert markers.mark_complete(tmp_path, KEY, job=0, overrides="", code=CODE) is None
    assert not (tmp_path / markers.MARKER_FILE).exists()


def test_changed_key_is_not_complete(tmp_path):
    _job(tmp_path)
    markers.mark_complete(tmp_path, KEY, job=0, overrides="", code=CODE)
    assert markers.stored_metrics(tmp_path, KEY.replace("0", "1"), record=False, code=CODE) is None
    assert markers.stored_metrics(tmp_path, KEY + " ", record=False, code=CODE) is None


@pytest.mark.parametrize("field", ["version", "sources_sha256"])
def test_other_code_is_not_complete(tmp_path, field):
    """A job computed by other code (another version, or an edited source) is recomputed."""
    _job(tmp_path)
    markers.mark_complete(tmp_path, KEY, job=0, overrides="", code=CODE)
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) is not None
    other = CODE | {field: "1.0.0" if field == "version" else "cd" * 32}
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=other) is None


@pytest.mark.parametrize("change", ["rewritten", "same size", "appended", "missing"])
def test_changed_or_missing_file_is_not_complete(tmp_path, change):
    _job(tmp_path)
    markers.mark_complete(tmp_path, KEY, job=0, overrides="", code=CODE)
    f = tmp_path / METRICS_FILE
    data = f.read_bytes()
    if change == "rewritten":
        f.write_text(json.dumps({**METRICS, "min_true_h": 0.5}))
    elif change == "same size":
        f.write_bytes(data.replace(b"0.25", b"0.26"))
    elif change == "appended":
        f.write_bytes(data + b"\n")
    else:
        f.unlink()
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) is None


@pytest.mark.parametrize("content", [
    b"", b"{", b"not json", b"null", b"[]", b'"a string"', b"{}",
    b'{"job_key_sha256": null, "files": {}}',
    b'{"files": {"metrics.json": "00"}}',
    b"\xff\xfe binary",
])
def test_corrupt_marker_is_not_complete(tmp_path, content):
    _job(tmp_path)
    (tmp_path / markers.MARKER_FILE).write_bytes(content)
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) is None


@pytest.mark.parametrize("files", [
    "not a dict", ["metrics.json"], {}, {"records.npz": "00"}, {"metrics.json": 7},
    {"metrics.json": None},
])
def test_marker_with_bad_file_table_is_not_complete(tmp_path, files):
    """The marker's key matches but its file table is wrong: never complete, never raises."""
    _job(tmp_path)
    marker = {"job_key_sha256": markers.sha256(KEY), "files": files}
    (tmp_path / markers.MARKER_FILE).write_text(json.dumps(marker))
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) is None


def test_marker_of_non_dict_metrics_is_not_complete(tmp_path):
    """metrics.json that is valid JSON but not an object (its hash recorded) is not complete."""
    write_atomic(tmp_path / METRICS_FILE, b"[1, 2]\n")
    markers.mark_complete(tmp_path, KEY, job=0, overrides="", code=CODE)
    assert (tmp_path / markers.MARKER_FILE).is_file()
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) is None


def test_missing_folder_is_not_complete(tmp_path):
    assert markers.stored_metrics(tmp_path / "nowhere", KEY, record=False, code=CODE) is None
    markers.unmark(tmp_path / "nowhere")  # nothing to drop: no error


def test_unmark_drops_marker_and_temp_files(tmp_path):
    m = _job(tmp_path, records=True)
    markers.mark_complete(tmp_path, KEY, job=0, overrides="", code=CODE)
    # what calm_jax.io.files.write_atomic leaves behind when killed mid-write
    tmps = [tmp_path / f".{name}.k1ll3d.tmp" for name in (*markers.OUTPUT_FILES,
                                                         markers.MARKER_FILE)]
    for t in tmps:
        t.write_bytes(b"partial")
    other = tmp_path / ".other.json.x.tmp"  # not one of the job's files: left alone
    other.write_bytes(b"x")
    markers.unmark(tmp_path)
    assert not (tmp_path / markers.MARKER_FILE).exists()
    assert not any(t.exists() for t in tmps)
    assert other.exists()
    # the outputs stay (the rerun replaces them), but without the marker nothing is complete
    assert json.loads((tmp_path / METRICS_FILE).read_text()) == m
    assert (tmp_path / markers.RECORDS_FILE).is_file()
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) is None
    markers.unmark(tmp_path)  # idempotent


def test_marker_is_written_atomically(tmp_path, monkeypatch):
    """A writer killed while it writes the marker leaves no marker and no temp file: the
    folder never looks complete with a half-written marker."""
    _job(tmp_path)

    def killed(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", killed)  # the marker's bytes are written, not yet renamed
    with pytest.raises(KeyboardInterrupt):
        markers.mark_complete(tmp_path, KEY, job=0, overrides="", code=CODE)
    monkeypatch.undo()
    assert not (tmp_path / markers.MARKER_FILE).exists()
    assert not list(tmp_path.glob(".*.tmp"))
    assert markers.stored_metrics(tmp_path, KEY, record=False, code=CODE) is None


@pytest.mark.subprocess
def test_plugin_modules_import_no_jax():
    """markers and summary run in Hydra's plugin scan: importing them must not start jax."""
    import subprocess
    import sys

    code = ("import sys\n"
            "import hydra_plugins.calm_batched_launcher.markers\n"
            "import hydra_plugins.calm_batched_launcher.summary\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib')))\n")
    r = subprocess.run([sys.executable, "-c", code], text=True, capture_output=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
