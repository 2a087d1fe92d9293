"""The dataset job against a careless user's, a corrupt disk's and a cluster's worst day: each
case ends in one clear line (exit 2, nothing written) or in a correct result with the bad rows
skipped and listed. The job runs in this process (``cli.main``) wherever it can, so that
mutation testing reaches it; subprocesses only where a process is the point."""
import json
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from densebody_addon.core import annot, dataset
from densebody_addon.job import folder, frames, lock as lock_mod, options as job_options

h5py = pytest.importorskip("h5py")
pytest.importorskip("scipy")

from tests.dataset_helpers import (NAN_ROWS, annot_at, in_process_args, job_args,  # noqa: E402,F401
                                   run_job, run_main, tree_digest)


def _data(job_inputs, n=None):
    d = {k: (list(v) if k == "imagename" else np.array(v)) for k, v in job_inputs["data"].items()}
    if n is not None:
        d = {k: v[:n] for k, v in d.items()}
    return d




def _refused(capsys, args, out, *words):
    code, lines = run_main(capsys, *args)
    assert code == 2, lines
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for w in words:
        assert w in lines[0], (w, lines)
    assert not os.path.exists(out), "a refused job left files"
    return lines[0]


# ---- names (D3, D5) ---------------------------------------------------------------------
@pytest.mark.parametrize("a,b", [("x.jpg", "./x.jpg"), ("d/x.jpg", "d//x.jpg"),
                                 ("x.jpg", "x.png"), ("/x.jpg", "x.jpg")])
def test_names_that_write_one_file_are_refused(job_inputs, tmp_path, capsys, a, b):
    data = _data(job_inputs, 20)
    data["imagename"][3], data["imagename"][11] = a, b
    out = tmp_path / "out"
    line = _refused(capsys, in_process_args(job_inputs, annot_at(tmp_path, data), out), out,
                    "key 'imagename'", "expected unique names", "rows 3 and 11")
    assert "maps/x.npy" in line or "maps/d/x.npy" in line


def test_names_differing_only_in_case_on_a_case_insensitive_disk(job_inputs, tmp_path,
                                                                 capsys):
    """OUT on a file system that does not tell case apart (a FAT drive, macOS' and Windows'
    defaults; here a FUSE one): rows 3 'S1/a.jpg' and 11 'S1/A.jpg' would write one map,
    the second over the first, so the job refuses them before any work, naming both; names
    whose folders differ only in case share the folder and run to the end; on this
    machine's own case-sensitive disk the two names are two maps."""
    from tests.dataset_helpers import case_insensitive_disk
    data = _data(job_inputs, 20)
    data["imagename"][3], data["imagename"][11] = "S1/a.jpg", "S1/A.jpg"
    clashing = annot_at(tmp_path, data, "clash.h5")
    data["imagename"][11] = "s1/b.jpg"
    folding = annot_at(tmp_path, data, "fold.h5")
    here = tmp_path / "here"
    assert run_main(capsys, *in_process_args(job_inputs, clashing, here))[0] == 0
    assert {p.name for p in (here / "maps" / "S1").iterdir()} == {"a.npy", "A.npy"}
    assert not job_options.case_insensitive(here)
    with case_insensitive_disk(tmp_path / "drive") as drive:
        assert job_options.case_insensitive(drive)          # empty: by a file of its own
        assert os.listdir(drive) == []                     # ... removed again
        out = os.path.join(drive, "Out", "job")
        line = _refused(capsys, in_process_args(job_inputs, clashing, out), out, "key 'imagename'",
                        "differ in more than case", "'maps/S1/a.npy' (row 3)",
                        "'maps/S1/A.npy' (row 11)", "does not tell them apart")
        assert out in line
        code, lines = run_main(capsys, *in_process_args(job_inputs, folding, out))
        assert code == 0, lines
        names = sorted(os.listdir(os.path.join(out, "maps", "s1")))
        assert names == ["a.npy", "b.npy"]
        # beyond ASCII the file systems' foldings differ from Unicode's full one: 'straße'
        # and 'strasse' are two files on NTFS and APFS, and stay two rows here
        checker = job_options.NameChecker(out, job_options.JobOptions(format="npy"), "A.h5")
        checker.add(0, "S1/straße.jpg")
        checker.add(1, "S1/strasse.jpg")
        assert job_options.case_insensitive(out)            # by the names now in it


@pytest.mark.parametrize("name,words", [
    ("a\x00b.jpg", ["NUL"]),
    ("x" * 300 + ".jpg", ["path component"]),
    ("/".join(["d" * 200] * 22) + "/x.jpg", ["a path over"]),
    ("dir/", ["a folder"]),
    ("../up.jpg", ["'..'"]),
])
def test_names_the_file_system_refuses_end_before_any_work(job_inputs, tmp_path, capsys,
                                                          name, words):
    data = _data(job_inputs, 20)
    data["imagename"][7] = name
    out = tmp_path / "out"
    _refused(capsys, in_process_args(job_inputs, annot_at(tmp_path, data), out), out, "key 'imagename'",
             "row 7", *words)


def test_a_name_that_is_another_names_folder_is_refused(job_inputs, tmp_path, capsys):
    data = _data(job_inputs, 20)
    data["imagename"][2], data["imagename"][9] = "a.jpg", "a.npy/x.jpg"
    out = tmp_path / "out"
    _refused(capsys, in_process_args(job_inputs, annot_at(tmp_path, data), out), out, "row 9",
             "needs the folder maps/a.npy")
    data["imagename"][2], data["imagename"][9] = "a.npy/x.jpg", "a.jpg"
    _refused(capsys, in_process_args(job_inputs, annot_at(tmp_path, data, "b.h5"), out), out, "row 9",
             "a folder row 2 needs")


def test_densebodys_leading_slash_is_relative_and_kept(job_inputs, tmp_path, capsys):
    data = _data(job_inputs, 20)
    data["imagename"] = ["/" + n for n in data["imagename"]]
    out = tmp_path / "out"
    code, lines = run_main(capsys, *in_process_args(job_inputs, annot_at(tmp_path, data), out))
    assert code == 0, lines
    ds = dataset.load_dataset(out)
    kept = [n for k, n in enumerate(data["imagename"]) if k not in NAN_ROWS]
    assert list(ds["imagename"]) == kept                          # as given
    assert all(not m.startswith("/") for m in ds["mapname"])
    assert all((out / m).is_file() for m in ds["mapname"])       # under OUT


@pytest.mark.parametrize("extra,said", [
    (["--size", "x"], "error: argument --size: invalid int value: 'x' (see --help)"),
    (["--format", "gif"], "error: argument --format: invalid choice: 'gif'"),
    (["--value-range", "1", "2"], "error: argument --value-range: expected 6 arguments"),
    (["--no-such-option"], "error: unrecognized arguments: --no-such-option"),
])
def test_a_usage_error_is_one_line(job_inputs, tmp_path, extra, said):
    """argparse's usage errors end as every other bad input: status 2 and one line (argparse
    prints its whole usage first; --help still does)."""
    res = run_job(*job_args(job_inputs, tmp_path / "out"), *extra)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert res.stderr.startswith(said), res.stderr
    assert not (tmp_path / "out").exists()


def test_a_value_range_in_exponent_notation_is_numbers(job_inputs, tmp_path):
    """--value-range -1e3 ...: argparse took '-1e3' for an option and refused six good
    numbers."""
    out = tmp_path / "out"
    res = run_job(*job_args(job_inputs, out, "--encoding", "fixed", "--limit", "64",
                            "--value-range", "-1e3", "-2.5E+1", "-.5", "1e3", "25.", "0.5"))
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "job.json").read_text())["job"]["value_range"] == \
        [-1000.0, -25.0, -0.5, 1000.0, 25.0, 0.5]


# ---- rows no real dataset has (D7, D8, ranges) --------------------------------------------
def test_degenerate_and_wild_rows_are_skipped_with_their_reason(job_inputs, tmp_path, capsys):
    data = _data(job_inputs, 64)
    data["pose"][list(NAN_ROWS[:1])] = 0.0          # row 5: only the rows below are bad
    bad = {
        1: ("gt2d", lambda v: v * 1e300, frames.OUT_OF_RANGE),   # finite in f64, inf in f32
        2: ("gt3d", lambda v: v * 0.0, frames.DEGENERATE),        # a point
        3: ("gt2d", _collinear, frames.DEGENERATE),
        4: ("pose", lambda v: v * 0 + 1e30, frames.OUT_OF_RANGE),
        5: ("shape", lambda v: v * 0 + 500.0, frames.OUT_OF_RANGE),
        6: ("gt3d", lambda v: _line3d(v), frames.DEGENERATE),
    }
    for row, (key, change, _) in bad.items():
        data[key][row] = change(np.array(data[key][row], dtype=float))
    out = tmp_path / "out"
    code, lines = run_main(capsys, *in_process_args(job_inputs, annot_at(tmp_path, data), out))
    assert code == 0, lines
    report = json.loads((out / "report.json").read_text())
    got = {s["row"]: s["reason"] for s in report["skipped_rows"]}
    assert got == {row: frames.SKIP_REASONS[r] for row, (_, _, r) in bad.items()}
    ds = dataset.load_dataset(out)
    assert len(ds["imagename"]) == 64 - len(bad)
    for key in ("map_offset", "map_scale", "align_scale", "gt2d"):
        assert np.isfinite(ds[key]).all(), key
    assert (ds["align_scale"] > 0).all()
    for row in bad:
        name = job_options.map_name(data["imagename"][row], job_options.JobOptions(format="npy"))
        assert not (out / name).exists()


def _collinear(gt2d_flat):
    g = gt2d_flat.reshape(14, 3).copy()
    g[:, 1] = 2.0 * g[:, 0] + 5.0                                 # every joint on one line
    return g.reshape(-1)


def _line3d(gt3d_flat):
    g = gt3d_flat.reshape(14, 3).copy()
    t = np.linspace(0, 1, 14)
    g[:] = t[:, None] * np.array([0.1, 0.5, 0.2])
    return g.reshape(-1)


def test_overflow_past_the_range_checks_is_caught_after_conversion(job_inputs, tmp_path,
                                                                  capsys, monkeypatch):
    """The second line of defence: with the range check out of the way, a gt2d finite in
    float64 and infinite in float32 is still skipped, for overflow, not written as NaN."""
    monkeypatch.setattr(frames, "GT2D_MAX", np.inf)
    data = _data(job_inputs, 20)
    data["gt2d"][2] = np.array(data["gt2d"][2], float) * 1e300
    out = tmp_path / "out"
    code, lines = run_main(capsys, *in_process_args(job_inputs, annot_at(tmp_path, data), out))
    assert code == 0, lines
    report = json.loads((out / "report.json").read_text())
    got = {s["row"]: s["reason"] for s in report["skipped_rows"]}
    assert got[2] == frames.SKIP_REASONS[frames.OVERFLOW]
    assert np.isfinite(dataset.load_dataset(out)["map_scale"]).all()


def test_every_row_degenerate_gives_an_empty_dataset(job_inputs, tmp_path, capsys):
    data = _data(job_inputs, 20)
    data["gt3d"] = data["gt3d"] * 0.0
    out = tmp_path / "out"
    code, lines = run_main(capsys, *in_process_args(job_inputs, annot_at(tmp_path, data), out))
    assert code == 0, lines
    report = json.loads((out / "report.json").read_text())
    assert report["kept"] == 0 and report["skipped"] == 20 and report["reflections_fixed"] == 0
    assert len(dataset.load_dataset(out)["imagename"]) == 0


def test_screen_rows_against_its_definition(job_inputs):
    """Each reason on its own, with the rest of the row ordinary."""
    with annot.open_annot(job_inputs["annot"]) as a:
        rows = a.rows(0, 8)
    rows = {k: (np.array(v) if k != "imagename" else v) for k, v in rows.items()}
    rows["valid"][:] = True
    rows["height"][1] = 0.0
    rows["width"][2] = -5.0
    rows["gt2d"][3] = rows["gt2d"][3, :1]                         # all at one point
    rows["pose"][4, 10] = 4 * np.pi + 0.01
    rows["valid"][5] = False
    expect = [0, frames.OUT_OF_RANGE, frames.OUT_OF_RANGE, frames.DEGENERATE,
              frames.OUT_OF_RANGE, frames.NONFINITE, 0, 0]
    assert frames.screen_rows(rows).tolist() == expect
    rows["pose"][4, 10] = 4 * np.pi - 0.01                        # just inside
    assert frames.screen_rows(rows)[4] == 0


def test_a_fixed_range_too_narrow_skips_and_lists_the_rows(job_inputs, tmp_path, capsys):
    out = tmp_path / "out"
    args = job_args(job_inputs, out, "--workers", "0", "--limit", "64", "--encoding", "fixed",
                    "--value-range", "0", "0", "0", "1", "1", "1")
    code, lines = run_main(capsys, *args)
    assert code == 0, lines
    report = json.loads((out / "report.json").read_text())
    assert report["kept"] == 0 and report["skipped"] == 64
    assert {s["row"] for s in report["skipped_rows"]
            if s["reason"] == frames.SKIP_REASONS[frames.OUTSIDE_VALUE_RANGE]} == \
        set(range(64)) - set(NAN_ROWS)
    assert not (out / "maps").exists() or not any((out / "maps").iterdir())
    assert not any(n.startswith(".tmp") for n in os.listdir(out))


# ---- annot.h5 files that cannot be read (D6, D9) ------------------------------------------
def test_an_empty_annot_is_refused(job_inputs, tmp_path, capsys):
    out = tmp_path / "out"
    path = annot_at(tmp_path, _data(job_inputs, 0))
    _refused(capsys, in_process_args(job_inputs, path, out), out, str(path), "at least one row")


def _pose_elsewhere(path, data, tmp_path, kind):
    """annot.h5 at ``path`` whose pose lives in another file: a virtual dataset over
    pose.h5, or external raw storage in pose.bin; ``kind`` says what of that is broken."""
    pose = np.asarray(data["pose"], np.float64)
    annot.write_annot(path, data)
    with h5py.File(path, "a") as fh:
        del fh["pose"]
        if kind.startswith("virtual"):
            with h5py.File(tmp_path / "pose.h5", "w") as src:
                src["pose" if "missing dataset" not in kind else "other"] = pose
            layout = h5py.VirtualLayout(shape=pose.shape, dtype="f8")
            layout[:] = h5py.VirtualSource("pose.h5", "pose", shape=pose.shape)
            fh.create_virtual_dataset("pose", layout, fillvalue=0)
        else:
            raw = pose.tobytes()
            (tmp_path / "pose.bin").write_bytes(raw[:len(raw) // 2] if "short" in kind else raw)
            name = "pose.bin" if "relative" in kind else str(tmp_path / "pose.bin")
            fh.create_dataset("pose", pose.shape, "f8", external=[(name, 0, len(raw))])
    if "missing file" in kind:
        os.remove(tmp_path / ("pose.h5" if kind.startswith("virtual") else "pose.bin"))


@pytest.mark.parametrize("kind,words", [
    ("virtual, missing file", ["key 'pose'", "sources exist", "pose.h5 missing"]),
    ("virtual, missing dataset", ["key 'pose'", "no dataset 'pose' in"]),
    ("external, missing file", ["key 'pose'", "external raw data files that exist"]),
    ("external, short file", ["key 'pose'", "external raw data of", "bytes"]),
    # HDF5 looks for a relative name in the working folder, not beside the file: there it is
    # not, and reading it would fail mid-run
    ("external, relative name beside the file", ["key 'pose'",
                                                 "external raw data files that exist"]),
])
def test_annot_values_in_other_files_must_be_there_whole(job_inputs, tmp_path, capsys, kind,
                                                         words):
    """HDF5 reads a virtual dataset's missing source as its fill value and a short external
    raw file as zeros, without a word: every row's pose was zero (the rest pose), a silently
    wrong dataset. Refused before any work (whole ones run: the next test)."""
    assert os.getcwd() != str(tmp_path)
    data = _data(job_inputs, 20)
    path = tmp_path / "annot.h5"
    _pose_elsewhere(path, data, tmp_path, kind)
    out = tmp_path / "out"
    _refused(capsys, in_process_args(job_inputs, path, out), out, str(path), *words)


@pytest.mark.parametrize("kind", ["virtual", "external"])
def test_annot_values_in_other_files_that_are_whole_run(job_inputs, tmp_path, capsys, kind):
    data = _data(job_inputs, 20)
    path = tmp_path / "annot.h5"
    _pose_elsewhere(path, data, tmp_path, kind)
    out = tmp_path / "out"
    code, lines = run_main(capsys, *in_process_args(job_inputs, path, out))
    assert code == 0, lines
    assert np.array_equal(dataset.load_dataset(out)["pose"],
                          np.asarray(data["pose"])[[r for r in range(20) if r not in NAN_ROWS]])


@pytest.mark.parametrize("kind", ["dangling soft link", "external link", "corrupt"])
def test_broken_hdf5_structures_are_one_line(job_inputs, tmp_path, capsys, kind):
    data = _data(job_inputs, 20)
    path = tmp_path / "annot.h5"
    if kind == "corrupt":
        annot.write_annot(path, data)
        raw = bytearray(path.read_bytes())
        # the symbol table and object headers after the superblock: overwrite them
        raw[96:2048] = b"\xff" * (2048 - 96)
        path.write_bytes(bytes(raw))
    else:
        gt3d = data.pop("gt3d")
        annot.write_annot(path, data)
        with h5py.File(path, "a") as fh:
            if kind == "dangling soft link":
                fh["gt3d"] = h5py.SoftLink("/nowhere")
            else:
                fh["gt3d"] = h5py.ExternalLink(str(tmp_path / "missing.h5"), "/gt3d")
        assert gt3d is not None
    out = tmp_path / "out"
    _refused(capsys, in_process_args(job_inputs, path, out), out, str(path))


def test_a_height_of_n_values_not_one_per_row_is_refused(job_inputs, tmp_path, capsys):
    """height as a (2, N / 2) array: N values, none of them a row's own (it passed the
    check at open and failed in the first chunk with NumPy's broadcast error)."""
    data = _data(job_inputs, 20)
    data["height"] = np.full((2, 10), 1000.0)
    path = annot_at(tmp_path, data)
    out = tmp_path / "out"
    _refused(capsys, in_process_args(job_inputs, path, out), out, str(path), "key 'height'",
             "one value or 20 (one per row)", "(2, 10)")


def test_rows_out_of_range_are_an_index_error(job_inputs):
    with annot.open_annot(job_inputs["annot"]) as a:
        for lo, hi in ((295, 305), (5, 0), (-1, 3)):
            with pytest.raises(IndexError, match=f"rows {lo}..{hi}: expected a range within "
                               "0..300"):
                a.rows(lo, hi)
        assert len(a.rows(290, 300)["pose"]) == 10


def test_names_that_are_not_strings_are_refused(job_inputs, tmp_path, capsys):
    """An object dataset of int arrays as imagename: each used to become a map named after
    the array's repr ('maps/[ 8  9 10 11].npy')."""
    data = _data(job_inputs, 20)
    names = data.pop("imagename")
    path = annot_at(tmp_path, dict(data, imagename=names))
    with h5py.File(path, "a") as fh:
        del fh["imagename"]
        ds = fh.create_dataset("imagename", (20,), dtype=h5py.vlen_dtype(np.int32))
        for i in range(20):
            ds[i] = np.arange(i % 5 + 1, dtype=np.int32) + i
    out = tmp_path / "out"
    _refused(capsys, in_process_args(job_inputs, path, out), out, str(path), "key 'imagename'",
             "expected strings or bytes", "ndarray", "row 0")


@pytest.mark.parametrize("workers", ["0", "2"])
def test_a_damaged_chunk_of_annot_ends_the_run_in_one_line(job_inputs, tmp_path, workers):
    """A block of annot.h5 whose checksum fails (HDF5's fletcher32 filter; a bad sector): the
    check at the start reads no rows, so the chunk that holds it fails mid-run: status 1 and
    one line naming the file, the key and the rows, what is done kept; it used to end in a
    traceback."""
    data = _data(job_inputs, 300)
    path = tmp_path / "annot.h5"
    with h5py.File(path, "w") as fh:
        annot.write_annot(tmp_path / "plain.h5", data)
        with h5py.File(tmp_path / "plain.h5") as plain:
            for key in plain:
                if key == "pose":
                    fh.create_dataset(key, data=plain[key][()], chunks=(20, 72),
                                      fletcher32=True)
                else:
                    plain.copy(key, fh)
    with h5py.File(path) as fh:
        at = fh["pose"].id.get_chunk_info_by_coord((180, 0)).byte_offset + 100
    raw = bytearray(path.read_bytes())
    raw[at] ^= 0xFF
    path.write_bytes(bytes(raw))
    out = tmp_path / "out"
    res = run_job(*job_args(dict(job_inputs, annot=path), out, "--workers", workers))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 1, res.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert f"{path}: key 'pose': rows 128..192 cannot be read" in lines[0], lines
    assert "what is done is kept" in lines[0]
    assert (out / "parts").is_dir() and len(os.listdir(out / "parts")) >= 1


# ---- job folders that are not what they claim (D15, D21) ----------------------------------
@pytest.mark.parametrize("content", ["[1, 2]", '{"job": 5}', "{not json", "",
                                     "[" * 100000 + "]" * 100000,       # RecursionError
                                     '{"name": "my other project"}'])
def test_a_bad_job_json_is_one_line_for_a_run_and_a_merge(job_inputs, tmp_path, capsys,
                                                         content):
    """A folder whose job.json is not this job's is refused in one line, by a run and by a
    merge, and left as it was: nothing added to it (it used to gain parts/ and a log)."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "job.json").write_text(content)
    (out / "theirs.txt").write_text("someone's file")
    code, lines = run_main(capsys, *job_args(job_inputs, out, "--workers", "0"))
    assert code == 2 and len(lines) == 1 and "job.json" in lines[0], lines
    code, lines = run_main(capsys, "--merge", out)
    assert code == 2 and len(lines) == 1 and "job.json" in lines[0], lines
    assert (out / "job.json").read_text() == content           # left as it was
    assert sorted(os.listdir(out)) == ["job.json", "theirs.txt"]


def test_a_uv_template_found_in_out_is_replaced_by_the_jobs(job_inputs, small_body, tmp_path,
                                                           capsys):
    """OUT/uv_template.npz is the template the maps were made with: one found in a new OUT
    (another template, left by hand) used to be kept; it is written over with the job's, and
    the run ends with a clean run's bytes."""
    clean, out = tmp_path / "clean", tmp_path / "out"
    assert run_main(capsys, *job_args(job_inputs, clean, "--workers", "0"))[0] == 0
    out.mkdir()
    other = tmp_path / "other_body"
    other.mkdir()
    _template_of(small_body, other / "t.npz", size=96)
    (out / "uv_template.npz").write_bytes((other / "t.npz").read_bytes())
    assert run_main(capsys, *job_args(job_inputs, out, "--workers", "0"))[0] == 0
    assert tree_digest(out) == tree_digest(clean)


def test_merge_refuses_an_annot_edited_after_the_shards(job_inputs, tmp_path, capsys):
    data = _data(job_inputs, 128)
    path = annot_at(tmp_path, data)
    out = tmp_path / "out"
    for k in range(2):
        code, lines = run_main(capsys, *in_process_args(job_inputs, path, out, "--shard", f"{k}/2"))
        assert code == 0, lines
    data["pose"][70] = data["pose"][70] + 0.1
    data["imagename"][70] = "renamed.jpg"
    annot.write_annot(path, data)
    code, lines = run_main(capsys, "--merge", out)
    assert code == 2 and len(lines) == 1, lines
    assert str(path) in lines[0] and "changed since the job ran" in lines[0]
    assert not (out / "annot_convert.npy").exists()


def test_a_failed_merge_after_an_unsharded_run_says_what_failed(job_inputs, tmp_path,
                                                               capsys):
    """A part file lost between the work and the merge (a disk's fault): the message says
    which rows were not written, not to run other shards."""
    out = tmp_path / "out"
    code, lines = run_main(capsys, *job_args(job_inputs, out, "--workers", "0", "--limit", "128"))
    assert code == 0
    os.remove(out / "annot_convert.npy")
    with open(folder.part_path(str(out), 1), "wb") as fh:
        fh.write(b"truncated")
    from densebody_addon.job import runner
    real = runner.work
    runner.work = lambda *a, **k: 0                  # the work "succeeds" without writing
    try:
        code, lines = run_main(capsys, *job_args(job_inputs, out, "--workers", "0",
                                                 "--limit", "128"))
    finally:
        runner.work = real
    assert code == 1 and "were not written (first: rows 64..)" in lines[-1], lines
    assert "shards" not in lines[-1]


def test_resume_redoes_a_part_that_does_not_load_or_holds_other_rows(job_inputs, tmp_path,
                                                                    capsys):
    out = tmp_path / "out"
    args = job_args(job_inputs, out, "--workers", "0", "--limit", "192")
    assert run_main(capsys, *args)[0] == 0
    clean = tree_digest(out)
    os.remove(out / "annot_convert.npy")
    with open(folder.part_path(str(out), 0), "wb") as fh:
        fh.write(b"\x93NUMPY garbage")
    part = np.load(folder.part_path(str(out), 2))
    part["row"] += 1                                # loads, but not chunk 2's rows
    np.save(folder.part_path(str(out), 2), part)
    assert folder.read_part(str(out), 2, 128, 192) is None
    assert run_main(capsys, *args)[0] == 0
    assert tree_digest(out) == clean


# ---- the lock on a cluster (D12, D13, D14) ------------------------------------------------
def _holder(path, age=0.0, **fields):
    path.write_text(json.dumps(fields) if fields else "")
    t = time.time() - age
    os.utime(path, (t, t))


def test_an_unreadable_lock_is_stale_after_the_grace_period(tmp_path):
    for content in ("", "{trunc", "[1]", "[" * 60000):      # the last: RecursionError
        path = tmp_path / ".lock-0-of-1"
        path.write_text(content)
        with pytest.raises(job_options.JobError, match="cannot be read yet"):
            lock_mod.JobLock(tmp_path, "0-of-1").acquire()
        t = time.time() - lock_mod.GRACE - 1
        os.utime(path, (t, t))
        held = lock_mod.JobLock(tmp_path, "0-of-1").acquire()
        assert json.loads(path.read_text())["token"] == held.token
        held.release()
        assert not path.exists()


def test_a_lock_of_another_host_needs_its_lease_to_run_out(tmp_path):
    path = tmp_path / ".lock-3-of-8"
    _holder(path, age=5, host="nodeA", pid=os.getpid(), pid_ns="pid:[1]", token="a")
    with pytest.raises(job_options.JobError, match="host nodeA"):
        lock_mod.JobLock(tmp_path, "3-of-8", host="nodeB").acquire()
    # its pid is alive here, but on another host that says nothing: only the lease counts
    _holder(path, age=lock_mod.LEASE + 1, host="nodeA", pid=os.getpid(), pid_ns="pid:[1]",
            token="a")
    held = lock_mod.JobLock(tmp_path, "3-of-8", host="nodeB").acquire()
    assert json.loads(path.read_text())["host"] == "nodeB"
    held.release()


def test_slurm_requeue_takes_the_lock_of_the_earlier_attempt(tmp_path):
    path = tmp_path / ".lock-3-of-8"
    before = {"slurm_job": "777", "slurm_task": "3", "slurm_restart": "0"}
    _holder(path, age=1, host="nodeA", pid=12345, pid_ns="pid:[1]", token="a", **before)
    env = {"SLURM_ARRAY_JOB_ID": "777", "SLURM_ARRAY_TASK_ID": "3", "SLURM_RESTART_COUNT": "1"}
    held = lock_mod.JobLock(tmp_path, "3-of-8", host="nodeB", environ=env).acquire()
    held.release()
    # another task of the same array is not the same attempt
    _holder(path, age=1, host="nodeA", pid=12345, pid_ns="pid:[1]", token="a", **before)
    other = dict(env, SLURM_ARRAY_TASK_ID="4")
    with pytest.raises(job_options.JobError, match="another run"):
        lock_mod.JobLock(tmp_path, "3-of-8", host="nodeB", environ=other).acquire()


def test_the_holder_refreshes_its_lease_and_knows_when_it_lost_it(tmp_path):
    held = lock_mod.JobLock(tmp_path, "0-of-1", heartbeat=0.05).acquire()
    path = tmp_path / ".lock-0-of-1"
    t = time.time() - 100
    os.utime(path, (t, t))
    deadline = time.time() + 5
    while os.stat(path).st_mtime < time.time() - 10 and time.time() < deadline:
        time.sleep(0.02)
    assert os.stat(path).st_mtime > time.time() - 10, "the heartbeat did not refresh the lock"
    _holder(path, host="elsewhere", pid=1, pid_ns="x", token="other")   # taken over
    deadline = time.time() + 5
    while not held.lost and time.time() < deadline:
        time.sleep(0.02)
    assert held.lost
    held.release()
    assert json.loads(path.read_text())["token"] == "other"   # not ours: left alone


def test_two_runs_judging_one_stale_lock_do_not_both_hold_it(tmp_path):
    path = tmp_path / ".lock-0-of-1"
    _holder(path, age=lock_mod.LEASE + 5, host="gone", pid=1, pid_ns="x", token="old")
    first = lock_mod.JobLock(tmp_path, "0-of-1")
    judged = first._read()[2]         # what both runs saw: the stale file
    first.acquire()
    second = lock_mod.JobLock(tmp_path, "0-of-1")
    second.token = "late"
    second._take_over(judged)         # the late taker still believes in the old file
    assert json.loads(path.read_text())["token"] == first.token
    with pytest.raises(job_options.JobError, match="another run"):
        second.acquire()
    first.release()


@pytest.mark.skipif(subprocess.run(["unshare", "--uts", "--pid", "--fork", "--mount-proc",
                                    "true"], capture_output=True).returncode != 0,
                    reason="unshare of UTS and PID namespaces not allowed here")
def _tiled(job_inputs, n):
    """The session's annotation repeated to n rows, with unique names."""
    data = _data(job_inputs)
    reps = -(-n // len(data["pose"]))
    out = {k: (np.concatenate([v] * reps)[:n] if k != "imagename" else
               [f"{r}/{name}" for r in range(reps) for name in v][:n]) for k, v in data.items()}
    return out


def test_a_requeued_task_on_another_node_resumes(job_inputs, tmp_path):
    """Node A (its own host name and PID namespace) is killed mid-shard; the task re-queued
    on node B (this machine) resumes once A's lease is over, to the bytes of a clean run, and
    B's start leaves alone the temporaries of a live shard A runs."""
    big = tmp_path / "big.h5"            # long enough that node A is still working when killed
    annot.write_annot(big, _tiled(job_inputs, 6000))
    inputs = dict(job_inputs, annot=big)
    out = tmp_path / "out"
    args = job_args(inputs, out, "--workers", "1", "--shard", "0/2")
    clean = tmp_path / "clean"
    assert run_job(*job_args(inputs, clean, "--workers", "1", "--shard", "0/2")).returncode == 0
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    node_a = subprocess.Popen(
        ["unshare", "--uts", "--pid", "--fork", "--mount-proc", "sh", "-c",
         f"hostname nodeA && exec {sys.executable} blender_scripts/bake_dataset.py "
         + " ".join(f"'{a}'" for a in args)], env=env, start_new_session=True,
        stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / ".lock-0-of-2").exists() or not any((out / "parts").glob("*")):
        assert time.time() < deadline and node_a.poll() is None, node_a.stderr.read()
        time.sleep(0.01)
    os.killpg(node_a.pid, 9)                        # at its first chunk, mid-shard
    assert node_a.wait() == -9
    holder = json.loads((out / ".lock-0-of-2").read_text())
    assert holder["host"] == "nodeA"
    res = run_job(*args)
    assert res.returncode == 2 and "host nodeA" in res.stderr       # A's lease still runs
    t = time.time() - lock_mod.LEASE - 1
    os.utime(out / ".lock-0-of-2", (t, t))                           # ... and now it is over
    res = run_job(*args)
    assert res.returncode == 0, res.stderr
    assert tree_digest(out) == tree_digest(clean)


# ---- a model that cannot pose the rows (found by the session-7 attack) ----------------------
@pytest.mark.parametrize("what,words", [
    ("5 betas", ["key 'shapedirs'", "at least 10 shape directions", "found 5"]),
    ("25 joints", ["key 'weights'", "SMPL's 24 joints", "found 25"]),
    ("5 cocoplus rows", ["key 'cocoplus_regressor'", "14 LSP joints", "found 5"]),
])
def test_a_model_that_cannot_pose_the_rows_is_refused(job_inputs, tmp_path, capsys, what,
                                                      words):
    """A model file whose arrays load but do not fit annot.h5's rows (fewer betas than its
    shape's 10, another joint count than its pose's 24, too few rows in the LSP regressor)
    is refused before any work, in one line naming the key: it used to fail in the first
    chunk with a traceback, OUT made."""
    import dataclasses
    from densebody_addon.core import smpl
    model = smpl.load_model(job_inputs["model"])
    if what == "5 betas":
        model = dataclasses.replace(model, shapedirs=model.shapedirs[:, :, :5])
    elif what == "25 joints":
        nj = model.num_joints
        w = np.concatenate([model.weights, np.zeros((model.num_vertices, 1))], axis=1)
        jr = np.concatenate([model.J_regressor, model.J_regressor[-1:]], axis=0)
        pd = np.concatenate([model.posedirs, np.zeros(model.posedirs.shape[:2] + (9,))],
                            axis=2)
        model = dataclasses.replace(model, weights=w, J_regressor=jr, posedirs=pd,
                                    parents=np.append(model.parents, nj - 1))
    else:
        model = dataclasses.replace(model, regressors={"cocoplus":
                                                       model.regressors["cocoplus"][:5]})
    path = tmp_path / "model.npz"
    model.save_npz(path)
    out = tmp_path / "out"
    args = in_process_args(dict(job_inputs, model=path), job_inputs["annot"], out)
    line = _refused(capsys, args, out, *words)
    assert str(path) in line


# ---- a template of another body (D2) and a broken template (D10, D11) ---------------------
def _template_of(body, path, size=64):
    from densebody_addon.core import posmap, uvmap
    t = uvmap.UVTemplate(body.texcoords, body.faces_vt, body.faces, body.vt_to_v,
                         len(body.v_template))
    t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, size, 4, "extend"))
    t.save(path)
    return path


def test_a_template_of_another_body_with_as_many_vertices_is_refused(job_inputs, small_body,
                                                                    tmp_path, capsys):
    from densebody_addon.core import synthetic
    other = synthetic.make_body(seed=11, resolution=0.4)
    assert len(other.v_template) == len(small_body.v_template)
    path = _template_of(other, tmp_path / "other.npz")
    out = tmp_path / "out"
    args = job_args(job_inputs, out, "--workers", "0")
    args[args.index("--template") + 1] = path
    _refused(capsys, args, out, str(path), str(job_inputs["model"]))


def test_a_template_with_nan_weights_is_refused(job_inputs, tmp_path, capsys):
    import zipfile
    src = zipfile.ZipFile(job_inputs["template"])
    path = tmp_path / "nan.npz"
    with zipfile.ZipFile(path, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "lookup64_bary.npy":
                import io
                arr = np.load(io.BytesIO(data))
                arr = np.array(arr, dtype=arr.dtype)
                arr.reshape(-1)[5] = np.nan
                buf = io.BytesIO()
                np.save(buf, arr)
                data = buf.getvalue()
            dst.writestr(info, data)
    assert "lookup64_bary.npy" in src.namelist()
    out = tmp_path / "out"
    args = job_args(job_inputs, out, "--workers", "0")
    args[args.index("--template") + 1] = path
    _refused(capsys, args, out, str(path))


def test_a_disk_that_fills_mid_run_ends_in_one_line_and_resumes(job_inputs, tmp_path, capsys,
                                                                monkeypatch):
    """ENOSPC on the 5th file written: status 1, one line naming the file, no traceback; the
    same command afterwards ends with the bytes of an uninterrupted run."""
    clean = tmp_path / "clean"
    args = lambda out: job_args(job_inputs, out, "--workers", "0", "--limit", "192")  # noqa: E731
    assert run_main(capsys, *args(clean))[0] == 0
    from densebody_addon.core import files
    real, count = files.os.replace, {"n": 0}

    def full_disk(src, dst):
        count["n"] += 1
        if count["n"] == 5:
            raise OSError(28, "No space left on device", dst)
        return real(src, dst)
    monkeypatch.setattr(files.os, "replace", full_disk)
    out = tmp_path / "out"
    code, lines = run_main(capsys, *args(out))
    monkeypatch.setattr(files.os, "replace", real)
    assert code == 1 and len(lines) == 1 and "No space left on device" in lines[0], lines
    assert "Traceback" not in "\n".join(lines)
    assert run_main(capsys, *args(out))[0] == 0
    assert tree_digest(out) == tree_digest(clean)


# ---- found by a second read: take-over, heartbeat, events --------------------------------
def test_a_run_taken_over_leaves_its_successors_temporaries(job_inputs, tmp_path, capsys,
                                                            monkeypatch):
    """Run A is judged gone (SLURM re-queued its task) while it works; B takes the lock. A
    stops as lost and removes only its own temporary folder: B's goes on and B's output is
    the clean run's."""
    clean = tmp_path / "clean"
    args = lambda out: job_args(job_inputs, out, "--workers", "0")   # noqa: E731
    assert run_main(capsys, *args(clean))[0] == 0
    out = tmp_path / "out"
    from densebody_addon.job import runner
    real_work, seen = runner.work, {}

    def work_then_be_taken_over(out_, options, model, template, annot, chunks, tmp, stop):
        real_work(out_, options, model, template, annot, chunks[:2], tmp, stop)
        # B arrives: a re-queued attempt of the same SLURM task takes the lock over
        env = {"SLURM_ARRAY_JOB_ID": "9", "SLURM_ARRAY_TASK_ID": "0", "SLURM_RESTART_COUNT": "1"}
        b = lock_mod.JobLock(out_, "0-of-1", host="nodeB", environ=env)
        b.acquire()
        b_tmp = folder.sweep(out_, "0-of-1", b.token)
        (open(os.path.join(b_tmp, "b-in-flight"), "w")).close()
        seen.update(b=b, b_tmp=b_tmp)
        deadline = time.time() + 5
        while not stop() and time.time() < deadline:
            time.sleep(0.01)
        assert stop(), "A did not learn that it lost the lock"
        return 0
    monkeypatch.setenv("SLURM_ARRAY_JOB_ID", "9")
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "0")
    monkeypatch.setenv("SLURM_ARRAY_TASK_COUNT", "1")
    monkeypatch.setenv("SLURM_RESTART_COUNT", "0")
    monkeypatch.setattr(runner, "work", work_then_be_taken_over)
    monkeypatch.setattr(lock_mod, "HEARTBEAT", 0.05)
    monkeypatch.setattr(lock_mod.JobLock.__init__, "__defaults__",
                        (None, None, lock_mod.LEASE, 0.05, lock_mod.GRACE))
    code, lines = run_main(capsys, *args(out))
    assert code == 1 and "took this shard over" in lines[-1], lines
    assert os.path.exists(os.path.join(seen["b_tmp"], "b-in-flight")), "A removed B's folder"
    seen["b"].release()
    monkeypatch.undo()
    assert run_main(capsys, *args(out))[0] == 0
    assert tree_digest(out) == tree_digest(clean)


def test_a_live_holder_on_this_machine_keeps_its_lock_past_its_lease(tmp_path):
    held = lock_mod.JobLock(tmp_path, "0-of-1", heartbeat=100).acquire()   # never refreshes
    t = time.time() - lock_mod.LEASE - 10
    os.utime(tmp_path / ".lock-0-of-1", (t, t))                             # a suspended job
    with pytest.raises(job_options.JobError, match="another run"):
        lock_mod.JobLock(tmp_path, "0-of-1").acquire()
    held.release()


def test_a_lock_from_before_a_reboot_is_stale_at_once(tmp_path):
    path = tmp_path / ".lock-0-of-1"
    _holder(path, age=1, host=socket.gethostname(), boot="another-boot",
            pid_ns=lock_mod.pid_namespace(), pid=os.getpid(), token="old")
    lock_mod.JobLock(tmp_path, "0-of-1").acquire().release()


def test_a_heartbeat_that_cannot_renew_stops_the_holder_before_the_lease_ends(tmp_path,
                                                                            monkeypatch):
    held = lock_mod.JobLock(tmp_path, "0-of-1", lease=0.4, heartbeat=0.02).acquire()

    def failing_mount(*a, **k):
        raise OSError(116, "Stale file handle")
    monkeypatch.setattr(lock_mod.os, "utime", failing_mount)
    deadline = time.time() + 3
    while not held.lost and time.time() < deadline:
        time.sleep(0.01)
    assert held.lost and held._thread is not None
    monkeypatch.undo()
    held.release()


def test_a_watcher_gone_away_does_not_fail_a_finished_job(job_inputs, tmp_path, capsys):
    read, write = os.pipe()
    os.close(read)                                   # nobody reads the events
    out = tmp_path / "out"
    try:
        code, lines = run_main(capsys, *job_args(job_inputs, out, "--workers", "0",
                                                 "--limit", "64", "--events-fd", write))
    finally:
        try:
            os.close(write)
        except OSError:
            pass
    assert code == 0, lines
    assert (out / "annot_convert.npy").exists()
    # ... and bad input keeps its own status and line
    read, write = os.pipe()
    os.close(read)
    code, lines = run_main(capsys, *job_args(job_inputs, tmp_path / "o2", "--workers", "0",
                                             "--size", "63", "--events-fd", write))
    assert code == 2 and "no lookup table for size 63" in lines[-1], lines


def test_every_ending_is_an_event(job_inputs, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "maps").write_text("a file where the maps folder goes")
    events = tmp_path / "events.jsonl"
    code, lines = run_main(capsys, *job_args(job_inputs, out, "--workers", "0", "--limit", "64",
                                             "--events", events))
    assert code == 1
    got = [json.loads(x) for x in events.read_text().splitlines()]
    assert got[0]["event"] == "start" and got[-1]["event"] == "error"
    assert got[-1]["status"] == 1 and "maps" in got[-1]["message"]
    assert "error:" in (out / "bake_dataset.log").read_text()
