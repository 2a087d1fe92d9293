"""``make bench``: speed and memory figures, each against a baseline measured in the same run.

Writes the tables to BENCHMARKS.md (machine and date included) and prints them.
"""
import argparse
import datetime
import os
import platform
import subprocess
import sys
import time
import tracemalloc

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PX_OFFSET = np.array([128.0, 90.0, 40.0], np.float32)   # maps in image pixels: 180 px a metre
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))

from baseline_lbs import TextbookLBS  # noqa: E402

from densebody_addon.core import synthetic  # noqa: E402


def median_time(func, min_reps=5, min_seconds=1.0):
    func()
    times, start = [], time.perf_counter()
    while len(times) < min_reps or time.perf_counter() - start < min_seconds:
        t = time.perf_counter()
        func()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def peak_bytes(func):
    tracemalloc.start()
    func()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def lbs_figures(body, with_baseline=True):
    """bodies/s of ours and of the baseline (or nan) at batch 1, 64, 512, and the memory
    growth."""
    model = body.model()
    baseline = TextbookLBS(model)
    rng = np.random.default_rng(0)
    rows = []
    for n in (1, 64, 512):
        pose = (rng.normal(size=(n, 72)) * 0.3).astype(np.float32)
        betas = rng.normal(size=(n, 10)).astype(np.float32)
        ours = median_time(lambda: model.forward(pose, betas))
        if with_baseline:
            base = n / median_time(lambda: baseline.forward(pose, betas), min_reps=3)
            got = model.forward(pose, betas).vertices
            assert np.abs(got - baseline.forward(pose, betas)[0]).max() < 1e-4
        else:
            base = float("nan")
        rows.append((n, n / ours, base))
    mem = {}
    for n in (64, 512):
        pose = np.zeros((n, 72), np.float32)
        model.forward(pose[:1])  # buffers are made once per model, not per call
        mem[n] = peak_bytes(lambda: model.forward(pose, np.zeros((n, 10), np.float32)))
    return {"rows": rows, "mem": mem, "numpy": np.__version__, "blas": blas_name(),
            "nv": model.num_vertices}


LBS_ENVS = [  # label, interpreter, extra environment
    ("NumPy 1.26 (bpy venv)", os.path.join(ROOT, ".venv", "bin", "python"), {}),
    ("NumPy 1.26, OPENBLAS_CORETYPE=SkylakeX", os.path.join(ROOT, ".venv", "bin", "python"),
     {"OPENBLAS_CORETYPE": "SkylakeX"}),
    ("NumPy 2.x (core venv)", os.path.join(ROOT, ".venv-np2", "bin", "python"), {}),
]


def lbs_section(body, runs=3):
    """Each environment in its own process, ``runs`` times, interleaved: this VM's speed drifts
    by up to 2x over a minute, so one process per environment says more about the minute than
    about the environment."""
    import json
    by_env = {}
    for run in range(runs):
        for label, python, extra in LBS_ENVS:
            if not os.path.exists(python):
                continue
            env = dict(os.environ, **extra)
            flags = ["--lbs-json"] + (["--no-baseline"] if run else [])
            out = subprocess.run([python, os.path.abspath(__file__)] + flags, env=env,
                                 capture_output=True, text=True, check=True)
            by_env.setdefault(label, []).append(json.loads(out.stdout.strip().splitlines()[-1]))
    nv = next(iter(by_env.values()))[0]["nv"]
    lines = ["## LBS forward pass (float32, synthetic body of real size)", "",
             f"{nv} vertices, 24 joints, 10 betas, 207 pose correctives. Each environment in "
             f"its own process, {runs} processes each, interleaved; a figure is the median over "
             "the processes of each one's median, with the range over processes in brackets. "
             "Baseline: the textbook NumPy port of smplx's `lbs` (einsum for blend shapes "
             "and skinning), in the first process of each environment, same inputs.", "",
             "| environment | batch | ours (bodies/s) | textbook NumPy (bodies/s) | speed-up |",
             "|---|---:|---:|---:|---:|"]
    best = 0.0
    for label, results in by_env.items():
        for i, n in enumerate(r[0] for r in results[0]["rows"]):
            ours = np.array([res["rows"][i][1] for res in results])
            base = results[0]["rows"][i][2]
            ratio = np.median(ours) / base
            lines.append(f"| {label} ({results[0]['blas']}) | {n} | {np.median(ours):,.0f} "
                         f"[{ours.min():,.0f}-{ours.max():,.0f}] | {base:,.0f} | "
                         f"{ratio:.1f}x |")
            if n == 64:
                best = max(best, float(np.median(ours)))
    lines.append("")
    for label, results in by_env.items():
        mem = {int(k): v for k, v in results[0]["mem"].items()}
        per_body = (mem[512] - mem[64]) / (512 - 64)
        lines.append(f"- memory, {label}: peak traced per call {mem[64] / 1e6:.1f} MB at batch 64, "
                     f"{mem[512] / 1e6:.1f} MB at 512: {per_body / 1e3:.0f} kB per body "
                     f"({per_body / (nv * 12):.1f}x its {nv * 12 / 1e3:.0f} kB of output), linear.")
    lines += ["", f"Goal: >= 4,000 bodies/s at batch 64. Best environment: {best:,.0f} bodies/s "
              f"({'met' if best >= 4000 else 'NOT met'})."]
    return lines


def blas_name():
    try:  # NumPy >= 1.26
        info = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        return f"{info['name']} {info.get('version', '')}".strip()
    except Exception:
        return "BLAS unknown"


def model_files_section(body):
    import tempfile
    from densebody_addon.core import smpl
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        writers = {"basicModel pkl (chumpy, csc)": synthetic.write_basic_model_pkl,
                   "HMR pkl (chumpy, csc, cocoplus)": synthetic.write_hmr_pkl,
                   "smplx-style npz": synthetic.write_smplx_npz,
                   "our npz (save_npz)": lambda b, p: b.model().save_npz(p)}
        for k, (label, write) in enumerate(writers.items()):
            path = os.path.join(tmp, f"m{k}.npz" if "npz" in label else f"m{k}.pkl")
            write(body, path)
            rows.append(f"| {label} | {os.path.getsize(path) / 1e6:.1f} MB | "
                        f"{median_time(lambda: smpl.load_model(path), min_reps=3):.3f} s |")
    return ["## Model files (real-size synthetic body)", "",
            "Load = restricted unpickling (or npz read) + all checks; median of runs.", "",
            "| layout | size | load |", "|---|---:|---:|"] + rows


def machine():
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(l.split(":", 1)[1].strip() for l in fh if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"


def template_section(body):
    """FBX import and UV template of the real-size body, against Blender's bare FBX import."""
    import tempfile
    from densebody_addon.blender import importer, scene, template
    with tempfile.TemporaryDirectory() as tmp:
        fbx, model = os.path.join(tmp, "body.fbx"), os.path.join(tmp, "model.npz")
        scene.write_synthetic_fbx(body, fbx)
        body.model().save_npz(model)

        def bare():
            scene.reset_scene()
            importer._run_importer(fbx, ".fbx")

        def ours():
            scene.reset_scene()
            return template.template_from_file(fbx, model)

        t_bare = median_time(bare, min_reps=3, min_seconds=0)
        t_ours = median_time(ours, min_reps=3, min_seconds=0)
        tpl = ours()[0]
        t_report = median_time(tpl.report, min_reps=3, min_seconds=0)
        size = os.path.getsize(fbx) / 1e6
    return ["## FBX import and UV template (real-size synthetic body)", "",
            f"FBX of {len(body.v_template)} vertices, 217 shape keys, 25 bones ({size:.0f} MB). "
            "Median of 3 runs in a fresh scene each.", "",
            "| step | seconds |", "|---|---:|",
            f"| Blender's FBX importer alone (baseline) | {t_bare:.2f} |",
            f"| ours: import + find body + model fit + template + report | {t_ours:.2f} |",
            f"| of which the report (charts, overlaps at 1024^2) | {t_report:.2f} |", "",
            f"Ours / bare import: {t_ours / t_bare:.2f}x. Goal: a few seconds at most."]


def _posed_frames(body, n, seed=0):
    rng = np.random.default_rng(seed)
    return body.model().forward(rng.normal(size=(n, 72)) * 0.35, rng.normal(size=(n, 10)),
                                dtype=np.float64).vertices


def _template_with_lookups(body, sizes):
    from densebody_addon.blender import bake, scene
    from densebody_addon.core import uvmap
    scene.reset_scene()
    t = uvmap.UVTemplate(body.texcoords, body.faces_vt, body.faces, body.vt_to_v,
                         len(body.v_template), rest_vertices=body.v_template)
    for size in sizes:
        t.add_lookup(bake.bake_lookup(t, size, margin=4))
    return t


def seed_solve_seconds_per_pixel(template, size, samples=60):
    """DenseBody's original method: a 3x3 solve against every triangle for each pixel."""
    tris = template.texcoords[template.vt_faces].astype(np.float64)
    mats = np.concatenate([tris.transpose(0, 2, 1), np.ones((len(tris), 1, 3))], axis=1)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for p in rng.integers(0, size * size, samples):
        r, c = divmod(int(p), size)
        target = np.array([(c + 0.5) / size, 1 - (r + 0.5) / size, 1.0])
        with np.errstate(all="ignore"):
            w = np.linalg.solve(mats, np.broadcast_to(target, (len(tris), 3))[..., None])
        np.flatnonzero(np.all(w[..., 0] > 1e-10, axis=1))
    return (time.perf_counter() - start) / samples


def textbook_lsq(template, maps, size):
    """The plain way to the same 0-round lsq answer: build R^T M, solve with scipy's spsolve."""
    from scipy.sparse.linalg import spsolve
    from densebody_addon.core import resample
    solver = resample.least_squares(template, size)
    n = len(maps)
    flat = np.take(maps.reshape(n, size * size, 3), solver.pixels, axis=1)
    rhs = solver.rows_t @ flat.transpose(1, 0, 2).reshape(len(solver.pixels), -1).astype(float)
    return spsolve(solver._system.tocsc(), rhs).reshape(-1, n, 3).transpose(1, 0, 2)


def maps_speed_section(body):
    from densebody_addon.blender import bake, scene
    from densebody_addon.core import uvmap
    scene.reset_scene()
    t = uvmap.UVTemplate(body.texcoords, body.faces_vt, body.faces, body.vt_to_v,
                         len(body.v_template), rest_vertices=body.v_template)
    t_lookup = median_time(lambda: bake.bake_lookup(t, 512, margin=4), min_reps=3,
                           min_seconds=0)
    per_pixel = seed_solve_seconds_per_pixel(t, 512)
    seed_total = per_pixel * 512 * 512
    t.add_lookup(bake.bake_lookup(t, 256, margin=4))
    frames = _posed_frames(body, 64).astype(np.float32)
    t_maps = median_time(lambda: t.position_map(frames, 256)) / 64
    t_maps8 = median_time(lambda: t.position_map(frames[:8], 256)) / 8
    t_maps1 = median_time(lambda: t.position_map(frames[0], 256))
    t_bake = median_time(lambda: bake.bake_positions(t, frames[0], 256, margin=4),
                         min_reps=3, min_seconds=0)
    maps = t.position_map(frames, 256)
    rows = [f"| lookup tables 512x512 (Blender bake + margin passes) | {t_lookup:.2f} s | "
            f"seed per-pixel solve: {per_pixel * 1e3:.2f} ms/pixel x 512^2 = "
            f"{seed_total / 60:.1f} min (extrapolated from 60 pixels) | "
            f"{seed_total / t_lookup:,.0f}x |",
            f"| position maps 256x256 float32, batch 8 | {1 / t_maps8:,.0f} maps/s | "
            f"Blender bake of one frame: {1 / t_bake:.1f} maps/s | {t_bake / t_maps8:,.0f}x |",
            f"| position maps 256x256 float32, batch 64 | {1 / t_maps:,.0f} maps/s | | |",
            f"| position maps 256x256 float32, one map | {1 / t_maps1:,.0f} maps/s | | |"]
    t.resample(maps[:2], 256)  # factorise once
    t_textbook = median_time(lambda: textbook_lsq(t, maps, 256), min_reps=3, min_seconds=0) / 64
    for it in (0, 1, 2):
        t_lsq = median_time(lambda: t.resample(maps, 256, iterations=it), min_reps=3) / 64
        base = (f"textbook: scipy `spsolve` of the same normal equations per call "
                f"(factorises each time): {1 / t_textbook:,.1f} maps/s") if it == 0 else ""
        ratio = f"{t_textbook / t_lsq:,.0f}x" if it == 0 else ""
        rows.append(f"| resample lsq, {it} refinement rounds{' (default)' if it == 1 else ''}, "
                    f"batch 64 | {1 / t_lsq:,.0f} maps/s | {base} | {ratio} |")
        if it == 1:
            lsq_default = 1 / t_lsq
    t_one = median_time(lambda: t.resample(maps[0], 256))
    rows.append(f"| resample lsq (default), one map | {t_one * 1e3:.1f} ms ({1 / t_one:,.0f} maps/s) "
                f"| | |")
    enc8 = t.position_map(frames, 256, encoding="bbox").quantized(8)
    t.resample(enc8, 256)  # factorises for the lam their noise asks for
    t_png8 = median_time(lambda: t.resample(enc8, 256), min_reps=3) / 64
    rows.append(f"| resample lsq of 8-bit maps (their noise asks for lam ~0.2: every vertex "
                f"smoothed and refined; includes measuring it), batch 64 | {1 / t_png8:,.0f} "
                f"maps/s | | |")
    t_bil = median_time(lambda: t.resample(maps, 256, "bilinear"), min_reps=3) / 64
    t_db = median_time(lambda: t.resample(maps, 256, "densebody"), min_reps=3) / 64
    rows.append(f"| resample bilinear / densebody, batch 64 | {1 / t_bil:,.0f} / "
                f"{1 / t_db:,.0f} maps/s | | |")
    t_setup = median_time(lambda: t.__class__.resample(
        uvmap.UVTemplate(t.texcoords, t.vt_faces, t.faces, t.vt_to_v, t.num_vertices,
                         lookups=dict(t.lookups), rest_vertices=t.rest_vertices),
        maps[:1], 256), min_reps=3, min_seconds=0)
    rows.append(f"| lsq set-up (factorisation, once per template and size) + 1 map | "
                f"{t_setup:.2f} s | | |")
    return ["## UV position maps: speed", "",
            "Real-size synthetic body; posed frames; median of repeated runs. Position maps are "
            "one sparse product (scipy's, single-threaded: one core) per chunk of 16 maps, "
            "written pixel-major; batch 64 is slower per map because its 50 MB output no longer "
            "fits the cache (see the notes).", "",
            "| step | ours | baseline in the same run | ratio |", "|---|---:|---|---:|"] + rows + [
            "", f"Machine speed in this run: the seed's per-pixel solve took {per_pixel * 1e3:.2f} ms "
            f"a pixel; REFERENCE.md measured about 2.4 ms on this kind of machine, so this run "
            f"went {per_pixel / 2.4e-3:.1f}x slower than that (a shared VM; figures from one run "
            "to the next vary by up to 2x, the ratios much less).",
            "", "Goals: lookup tables at 512 in <= 2 s; >= 1,000 maps/s; lsq >= 200 maps/s. "
            f"Measured here: {t_lookup:.2f} s, {1 / t_maps8:,.0f} maps/s (batch 8), "
            f"{lsq_default:,.0f} maps/s (lsq default); at REFERENCE's machine speed (this run's "
            f"figures times {per_pixel / 2.4e-3:.1f}): {t_lookup / (per_pixel / 2.4e-3):.2f} s, "
            f"{per_pixel / 2.4e-3 / t_maps8:,.0f} and {lsq_default * per_pixel / 2.4e-3:,.0f} "
            "maps/s."]


def accuracy_section(body):
    from densebody_addon.core import resample as rs
    sizes = (128, 256, 512)
    t = _template_with_lookups(body, sizes)
    frames = _posed_frames(body, 4, seed=5)
    lines = ["## Resample accuracy (map -> vertices), millimetres", "",
             f"{len(frames)} posed and shaped frames of the real-size body. float: metric float32 "
             "maps; png16 / png8: bbox-encoded maps quantised exactly as the PNG files are "
             "(the file round trip is tested to reproduce it); noise N mm: float maps plus "
             "Gaussian noise of N mm on each component, as a network's prediction might be; 'in mm' / "
             "'in image px' the same maps in millimetres and in image pixels (180 px a metre, "
             "offset), the result converted back: the resample does not depend on units. "
             "`lsq` uses its defaults: 1 refinement round, lam chosen per map from the map's "
             "measured noise (column lam; 1e-6 is the exact lam); `lsq, lam 1e-6` forces the "
             "exact lam, for comparison. 'determined': vertices the pixels determine (the "
             "lsq solution does not move with the regulariser); 'no own pixel': vertices no "
             "covered pixel touches.", "",
             "| size | maps | method | lam | mean | median | max | mean, determined | "
             "mean, no own pixel |", "|---:|---|---|---:|---:|---:|---:|---:|---:|"]
    shares = []
    for size in sizes:
        enc = t.position_map(frames, size, encoding="bbox")
        exact = np.ascontiguousarray(t.position_map(frames.astype(np.float32), size))
        noise = np.random.default_rng(size).normal(size=exact.shape).astype(np.float32)
        variants = {"float": exact, "png16": enc.quantized(16), "png8": enc.quantized(8),
                    "noise 2 mm": exact + 0.002 * noise, "noise 5 mm": exact + 0.005 * noise,
                    "noise 5 mm, in mm": (exact + 0.005 * noise) * 1000,
                    "noise 5 mm, in image px": (exact + 0.005 * noise) * 180 + PX_OFFSET}
        units = {"noise 5 mm, in mm": (1000.0, 0.0), "noise 5 mm, in image px": (180.0, PX_OFFSET)}
        own = t.vertices_with_pixels(size)
        solver = rs.least_squares(t, size, rs.EXACT_LAM)
        determined = solver.determined
        shares.append((size, 1 - own.mean(), 1 - determined.mean()))
        for name, maps in variants.items():
            decoded = maps.decode() if hasattr(maps, "decode") else maps
            lam = rs.lam_for_noise(*solver.noise_and_laplacian_scale(decoded), solver)
            runs = [("lsq", {}, f"{np.median(lam):.2g}")]
            if name.startswith("noise"):
                runs.append(("lsq, lam 1e-6", {"lam": rs.EXACT_LAM}, "1e-06"))
            runs += [("bilinear", {"method": "bilinear"}, ""),
                     ("densebody", {"method": "densebody"}, "")]
            scale, shift = units.get(name, (1.0, 0.0))
            for label, kwargs, lam_text in runs:
                back = (t.resample(maps, size, **kwargs) - shift) / scale
                err = np.linalg.norm(back - frames, axis=2) * 1000
                lines.append(f"| {size} | {name} | {label} | {lam_text} | {err.mean():.3f} | "
                             f"{np.median(err):.3f} | {err.max():.1f} | "
                             f"{err[:, determined].mean():.4f} | {err[:, ~own].mean():.2f} |")
    lines += ["", "| size | vertices with no pixel of their own | vertices the data leave "
              "undetermined |", "|---:|---:|---:|"]
    lines += [f"| {s} | {a:.1%} | {b:.1%} |" for s, a, b in shares]
    lines += ["", "Goals at 256: lsq float <= 0.01 mm (determined) and <= 1 mm (all); png16 "
              "<= 0.1 / 1 mm; png8 <= 2 mm; each >= 3x better than densebody."]
    return lines


def _job_env():
    """The job's environment as a user's shell has it: compiled modules kept (this sandbox
    sets PYTHONDONTWRITEBYTECODE, which makes every start-up compile the package again)."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def _children_cpu():
    import resource
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def _timed_job(args, first_glob=None, cpu=None):
    """Seconds of the whole command; with ``first_glob``, also the seconds to its first
    map (polled every 5 ms); ``cpu`` (a list): the CPU seconds of the job and its workers
    appended."""
    import glob
    cpu0 = _children_cpu()
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "blender_scripts",
                                                          "bake_dataset.py"),
                             *map(str, args), "--quiet"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_job_env())
    first = None
    while proc.poll() is None:
        if first_glob and first is None and glob.glob(first_glob):
            first = time.perf_counter() - start
        time.sleep(0.005)
    wall = time.perf_counter() - start
    err = proc.stderr.read()
    if proc.returncode:
        raise RuntimeError(err[-2000:])
    if cpu is not None:
        cpu.append(_children_cpu() - cpu0)
    return (wall, first) if first_glob else wall


PROFILE_BUCKETS = [   # (label, file, function or None for every function of the file, cumulative)
    ("PNG encode (fpng)", "job/png.py", "encode_rgb8", True),
    ("map files: open, write, rename", "job/png.py", "write_png8", True),
    ("map product (scipy sparse, kron matvec)", "job/frames.py", "_product", True),
    ("quantise (scale vertices, cast)", "job/frames.py", "_scaled", True),
    ("quantise (scale vertices, cast) ", "job/frames.py", "_cast", True),
    ("LBS", "core/lbs.py", None, False),
    ("alignment", "core/align.py", None, False),
    ("encoding box", "job/frames.py", "encoding_of", True),
    ("screening rows", "job/frames.py", "screen_rows", True),
    ("annot.h5 reads (h5py)", "core/annot.py", "rows", True),
    ("part records (np.save)", "job/folder.py", "write_chunk", True),
]


def _job_profile(args, rows):
    """ms per frame by where they go: cProfile of the job's frame work in one process
    (``--workers 0``); start-up and merge apart."""
    import cProfile
    import pstats
    from densebody_addon.job.cli import main as job_main
    prof = cProfile.Profile()
    prof.enable()
    job_main(["bake_dataset.py", *map(str, args), "--workers", "0", "--quiet"])
    prof.disable()
    stats = pstats.Stats(prof).stats
    out = {}
    work = startup = merge = 0.0
    write_png = encode = 0.0
    for (path, _, func), (_, _, tt, ct, _) in stats.items():
        path = path.replace(os.sep, "/")
        if path.endswith("job/runner.py") and func == "work":
            work = ct
        if path.endswith("job/inputs.py") and func == "load_inputs":
            startup += ct
        if path.endswith("job/folder.py") and func == "merge":
            merge = ct
        for label, where, fname, cumulative in PROFILE_BUCKETS:
            if path.endswith(where) and (fname is None or fname == func):
                out[label.strip()] = out.get(label.strip(), 0.0) + (ct if cumulative else tt)
        if path.endswith("job/png.py") and func == "write_png8":
            write_png = ct
        if path.endswith("job/png.py") and func == "encode_rgb8":
            encode = ct
    if "map files: open, write, rename" in out:
        out["map files: open, write, rename"] = write_png - encode
    total = sum(tt for (_, _, tt, _, _) in stats.values())
    return {k: v / rows for k, v in out.items()}, work / rows, startup, merge, total


def _own_png(rgb, compress):
    """A PNG writer in NumPy (the Up filter, one IDAT), for comparison: ``compress(bytes)``."""
    import struct
    import zlib
    h, w, _ = rgb.shape
    rows = rgb.reshape(h, w * 3)
    raw = np.empty((h, w * 3 + 1), np.uint8)
    raw[:, 0] = 2
    raw[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=raw[1:, 1:])

    def chunk(kind, body):
        return (struct.pack(">I", len(body)) + kind + body
                + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", compress(raw.tobytes())) + chunk(b"IEND", b""))


def png_candidates(template, body, work, n=24):
    """Every 8-bit PNG encoder importable here on the same maps (the job's own, 256x256):
    ms a map (median; the file written and renamed, as the job does), kB a map, and whether
    the file decodes to the map's pixels (tests/png_reader.py; OpenCV too where installed)."""
    import zlib
    from densebody_addon.job import png as png_mod
    from densebody_addon.job.frames import FrameMaps
    sys.path.insert(0, ROOT)
    from tests.png_reader import read_png
    fm = FrameMaps(template, 256, kind="u8")
    verts = _posed_frames(body, n, seed=11).astype(np.float32)
    maps = []
    for v in verts:
        enc = (v - v.min(0)) / (v.max(0) - v.min(0))
        maps.append(fm.render(enc.astype(np.float32)).copy())
    cands = {}
    if png_mod.fpng_encoder():
        cands[f"fpng ({png_mod.fpng_encoder()}, the job's)"] = png_mod.encode_rgb8
    try:
        from densebody_addon.blender import images
        writer = images.MapWriter(256, "png8")
        cands["Blender image save (the fallback)"] = writer
    except ImportError:
        writer = None
    try:
        import cv2
        cands["OpenCV imencode, level 1"] = lambda m: cv2.imencode(
            ".png", np.ascontiguousarray(m[:, :, ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])[1]
    except ImportError:
        pass
    try:
        import imagecodecs
        cands["imagecodecs png_encode, level 1"] = lambda m: imagecodecs.png_encode(m, level=1)
    except ImportError:
        pass
    cands["NumPy Up filter + zlib level 1"] = lambda m: _own_png(m, lambda r: zlib.compress(r, 1))
    try:
        from isal import isal_zlib
        cands["NumPy Up filter + ISA-L level 1"] = lambda m: _own_png(
            m, lambda r: isal_zlib.compress(r, 1))
    except ImportError:
        pass
    times = {label: [] for label in cands}
    sizes = {label: [] for label in cands}
    same = dict.fromkeys(cands, True)
    for rep in range(5):       # interleaved, map by map: the VM's speed drifts
        for k, m in enumerate(maps):
            for c, (label, enc) in enumerate(cands.items()):
                path = os.path.join(work, f"cand{c}-{k}.png")
                t = time.perf_counter()
                if enc is writer:
                    writer.write(path, m)
                else:
                    data = enc(m)
                    tmp = path + ".part"
                    with open(tmp, "wb") as fh:
                        fh.write(data)
                    os.replace(tmp, path)
                times[label].append(time.perf_counter() - t)
                if rep == 0:
                    sizes[label].append(os.path.getsize(path))
                    same[label] &= bool(np.array_equal(read_png(path)[0], m))
    rows = [(label, float(np.median(times[label])), float(np.mean(sizes[label])), same[label])
            for label in cands]
    if writer is not None:
        writer.close()
    return rows


def _reads(paths_or_store, count=2000, seed=0):
    """Random reads a second: maps by index from a MapStore, or files by np.load / cv2."""
    rng = np.random.default_rng(seed)
    if hasattr(paths_or_store, "stored"):
        idx = rng.integers(0, len(paths_or_store), count)
        paths_or_store[0]
        start = time.perf_counter()
        for k in idx:
            paths_or_store[k]
        return count / (time.perf_counter() - start)
    paths, read = paths_or_store
    idx = rng.integers(0, len(paths), count)
    start = time.perf_counter()
    for k in idx:
        read(paths[k])
    return count / (time.perf_counter() - start)


LBS_NOMINAL = 5183   # bodies/s at batch 64, bpy venv: BENCHMARKS.md's LBS table, 2026-12-14


def dataset_section(body):
    """The whole dataset job, end to end, as a user runs it, in its formats; the encoders;
    the frame's profile; the fixed cost; the store's reader."""
    import shutil
    import tempfile
    from densebody_addon.core import annot, posmap, synthetic as syn, uvmap
    from densebody_addon.core.map_store import MapStore
    load_start = os.getloadavg()[0]
    rng = np.random.default_rng(0)
    cal_pose, cal_betas = (rng.normal(size=(64, 72)) * 0.3).astype(np.float32), \
        rng.normal(size=(64, 10)).astype(np.float32)
    cal_model = body.model()

    def calibrate():   # the machine's speed now: LBS at batch 64, the LBS table's workload
        return 64 / median_time(lambda: cal_model.forward(cal_pose, cal_betas), min_reps=5)
    speed_start = calibrate()
    work = tempfile.mkdtemp(prefix="bench_dataset_")
    model_path = os.path.join(work, "neutral_smpl_with_cocoplus_reg.pkl")
    syn.write_hmr_pkl(body, model_path)
    t = uvmap.UVTemplate(body.texcoords, body.faces_vt, body.faces, body.vt_to_v,
                         len(body.v_template), rest_vertices=body.v_template)
    t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, 256, 4, "extend"))
    tpl_path = os.path.join(work, "uv_template.npz")
    t.save(tpl_path)
    n, small = int(os.environ.get("BENCH_DATASET_ROWS", 6000)), 64   # fewer: a quick look
    annot.write_annot(os.path.join(work, "annot.h5"), syn.make_annot(body.model(), n, seed=3))
    base = ["--annot", os.path.join(work, "annot.h5"), "--smpl", model_path, "--template",
            tpl_path, "--size", 256]
    formats = {"png8 (default)": ["--format", "png8"], "h5 (uint8 store)": ["--format", "h5"],
               "npy (float32 files, no encoding)": ["--format", "npy"]}
    first_of = {"png8 (default)": "maps/*", "h5 (uint8 store)": "parts/maps-*.h5",
                "npy (float32 files, no encoding)": "maps/*"}
    runs, starts, reads, cpus = {}, {}, {}, {}
    try:
        candidates = png_candidates(t, body, work)
        _timed_job(base + ["--out", os.path.join(work, "warm"), "--limit", small, "--format",
                           "npy"])          # compiled modules written, files in the cache
        for rep in range(3):                # the fixed cost: a 64-row job, thrice, interleaved
            for label, extra in formats.items():
                out = os.path.join(work, f"small_{rep}")
                wall, first = _timed_job(base + ["--out", out, "--limit", small, *extra],
                                         os.path.join(out, first_of[label]))
                starts.setdefault(label, []).append((wall, first))
                shutil.rmtree(out)
        for limit in (n // 2, n):           # interleaved: the VM's speed drifts
            for label, extra in formats.items():
                out = os.path.join(work, f"out_{label.split()[0]}_{limit}")
                runs.setdefault(label, {})[limit] = _timed_job(
                    base + ["--out", out, "--limit", limit, *extra],
                    cpu=cpus.setdefault(label, []))
                if limit == n // 2:
                    shutil.rmtree(out)
        import_s = median_time(lambda: subprocess.run(
            [sys.executable, "-c", "import densebody_addon.job.runner, densebody_addon.job."
             "inputs, densebody_addon.job.frames, densebody_addon.job.png, scipy.sparse, h5py"],
            cwd=ROOT, env=_job_env(), check=True), min_reps=3, min_seconds=0)
        bare_s = median_time(lambda: subprocess.run([sys.executable, "-c", "pass"], check=True),
                             min_reps=3, min_seconds=0)
        store = MapStore(os.path.join(work, f"out_h5_{n}"))
        reads["MapStore (maps.h5), this job's reader"] = _reads(store)
        npy_dir = os.path.join(work, f"out_npy_{n}", "maps")
        npy_files = sorted(os.path.join(npy_dir, f) for f in os.listdir(npy_dir))
        reads["np.load of the npy job's files"] = _reads((npy_files, np.load))
        png_dir = os.path.join(work, f"out_png8_{n}", "maps")
        png_files = sorted(os.path.join(png_dir, f) for f in os.listdir(png_dir))
        try:
            import cv2
            reads["cv2.imread of the png8 job's files"] = _reads(
                (png_files, lambda p: cv2.imread(p, cv2.IMREAD_UNCHANGED)))
        except ImportError:
            pass
        store.close()
        sizes = {}                          # bytes of OUT a map
        for label in formats:
            folder = os.path.join(work, f"out_{label.split()[0]}_{n}")
            sizes[label] = sum(os.path.getsize(os.path.join(root, f))
                               for root, _, files in os.walk(folder) for f in files) / n
        profile, per_frame, startup, merge, _ = _job_profile(
            base + ["--out", os.path.join(work, "prof"), "--limit", 1024, "--format", "png8"],
            1024)
        profile_h5, per_frame_h5, _, _, _ = _job_profile(
            base + ["--out", os.path.join(work, "prof_h5"), "--limit", 1024, "--format", "h5"],
            1024)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    load_end = os.getloadavg()[0]
    speed_end = calibrate()
    slow = LBS_NOMINAL / (0.5 * (speed_start + speed_end))
    from densebody_addon.job import png as png_mod
    encoder = png_mod.fpng_encoder() or "Blender's image save (fpng not installed)"
    lines = ["## Dataset job (`bake_dataset.py`, end to end)", "",
             f"A synthetic annot.h5 of the real-size body, 256x256, align image, bbox encoding, "
             f"{os.cpu_count()} worker processes (the default; forked from the job after it has "
             f"loaded and checked everything), whole command timed as a user runs it "
             f"(start-up, validation, workers, merge). Steady rate: the extra {n // 2} rows of "
             f"the {n}-row run over the {n // 2}-row one (start-up and merge cancel out); the "
             "formats' runs interleaved. png8 maps written by "
             f"{encoder}; h5: uint8 maps in per-chunk HDF5 parts and OUT/maps.h5 over them; npy: "
             "float32 files, no quantisation or image encoding (the baseline). The machine's "
             f"load average (1 min) was {load_start:.1f} when this section began and "
             f"{load_end:.1f} when it ended ({os.cpu_count()} cores: above "
             f"{os.cpu_count()} other work took cores from the job). Machine speed: LBS at "
             f"batch 64 ran at {speed_start:,.0f} bodies/s before the runs and {speed_end:,.0f} "
             f"after, against {LBS_NOMINAL:,} in the LBS table of 2026-12-14 (bpy venv): this "
             + (f"run went {slow:.1f}x slower than that machine." if slow >= 1 else
                f"machine ran {1 / slow:.1f}x faster than that one."), "",
             "| format | rows | whole command | rows/s (whole) | rows/s (steady) | x npy (steady) "
             "| CPU ms a row (steady) | bytes a map | Human3.6M (312,188 rows) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    steady = {label: (n - n // 2) / max(times[n] - times[n // 2], 1e-9)
              for label, times in runs.items()}
    npy = steady["npy (float32 files, no encoding)"]
    cpu_row = {label: (c[1] - c[0]) / (n - n // 2) for label, c in cpus.items()}
    for label, times in runs.items():
        rate = steady[label]
        for limit, sec in times.items():
            lines.append(f"| {label} | {limit:,} | {sec:.1f} s | {limit / sec:,.0f} | "
                         f"{rate:,.0f} | {rate / npy:.2f} | {cpu_row[label] * 1e3:.2f} | "
                         f"{sizes[label] / 1e3:,.0f} kB | {312188 / rate / 60:.1f} min |")
    lines += ["", "CPU ms a row: the job's and its workers' CPU seconds (user + system) of the "
              "extra rows; with the cores to itself the job would run at about cores / that "
              f"(png8 {os.cpu_count() / cpu_row['png8 (default)']:,.0f}, h5 "
              f"{os.cpu_count() / cpu_row['h5 (uint8 store)']:,.0f}, npy "
              f"{os.cpu_count() / cpu_row['npy (float32 files, no encoding)']:,.0f} rows/s: a "
              "projection, not a measurement; the goals below are judged on the measured "
              "rates). CPU ratio png8 / npy: "
              f"{cpu_row['npy (float32 files, no encoding)'] / cpu_row['png8 (default)']:.2f}, "
              f"h5 / npy: "
              f"{cpu_row['npy (float32 files, no encoding)'] / cpu_row['h5 (uint8 store)']:.2f} "
              "(rate ratios, from CPU)."]
    png, h5 = steady["png8 (default)"], steady["h5 (uint8 store)"]
    lines += ["", f"At the 2026-12-14 machine speed (this run's rates x {slow:.1f}, a "
              f"scaling, not a measurement): png8 {png * slow:,.0f}, h5 {h5 * slow:,.0f}, npy "
              f"{npy * slow:,.0f} rows/s steady."]
    lines += ["", "8-bit PNG encoders on the same 24 maps of the job (256x256, encode + write "
              "+ rename a file, median of 5 passes interleaved map by map, this run):", "",
              "| encoder | ms a map | kB a map | decodes to the map's pixels |",
              "|---|---:|---:|---|"]
    for label, sec, size, same in sorted(candidates, key=lambda r: r[1]):
        lines.append(f"| {label} | {sec * 1e3:.2f} | {size / 1e3:.0f} | "
                     f"{'yes' if same else 'NO'} |")
    lines += ["", "Where a png8 frame's time goes (cProfile, the job in one process, 1,024 "
              "rows; start-up and merge apart):", "", "| part | ms per frame | share |",
              "|---|---:|---:|"]
    for name, sec in sorted(profile.items(), key=lambda kv: -kv[1]):
        lines.append(f"| {name} | {sec * 1000:.3f} | {sec / per_frame:.0%} |")
    rest = per_frame - sum(profile.values())
    lines.append(f"| the rest (NumPy glue, Python) | {rest * 1000:.3f} | {rest / per_frame:.0%} |")
    lines.append(f"| a frame, all (one process, profiled) | {per_frame * 1000:.3f} | 100% |")
    biggest = max(profile.items(), key=lambda kv: kv[1])
    lines += ["", f"h5 in the same profile: {per_frame_h5 * 1000:.3f} ms a frame, of which "
              + ", ".join(f"{k} {v * 1000:.3f}" for k, v in sorted(
                  profile_h5.items(), key=lambda kv: -kv[1])[:3]) + " ms.",
              f"Outside the frames (profiled, one process): loading and checking the inputs "
              f"{startup:.2f} s, the merge {merge:.2f} s for 1,024 rows."]
    lines += ["", f"Fixed cost: the whole command for {small} rows (median of 3; first map: "
              "when its file appears):", "", "| format | whole command | first map | goal: "
              "1.5 x steady per-row cost + 1 s |", "|---|---:|---:|---:|"]
    fixed_ok = True
    for label, got in starts.items():
        wall = float(np.median([w for w, _ in got]))
        first = float(np.median([f for _, f in got if f is not None] or [float("nan")]))
        goal = 1.5 * small / steady[label] + 1.0
        fixed_ok &= wall <= goal
        lines.append(f"| {label} | {wall:.2f} s | {first:.2f} s | {goal:.2f} s "
                     f"({'met' if wall <= goal else 'NOT met'}) |")
    lines += ["", f"Python start-up alone {bare_s:.2f} s; importing the job's modules with "
              f"NumPy, scipy.sparse and h5py {import_s:.2f} s (of every command)."]
    lines += ["", "Random reads of single maps (2,000 at random indices, warm page cache):", "",
              "| reader | maps/s |", "|---|---:|"]
    for label, rate in reads.items():
        lines.append(f"| {label} | {rate:,.0f} |")
    first_png = float(np.median([f for _, f in starts["png8 (default)"] if f is not None]
                                or [float("nan")]))
    lines += ["", f"Goals: png8 >= 0.8x npy's rate and >= 700 rows/s ({png / npy:.2f}x, "
              f"{png:,.0f} rows/s: {'met' if png >= 0.8 * npy and png >= 700 else 'NOT met'}); "
              f"h5 >= 1.0x npy's rate and >= 1,000 rows/s ({h5 / npy:.2f}x, {h5:,.0f} rows/s: "
              f"{'met' if h5 >= npy and h5 >= 1000 else 'NOT met'}); first map within a second "
              f"({first_png:.2f} s, png8: {'met' if first_png <= 1 else 'NOT met'}); a {small}-row "
              f"command within 1.5x the steady per-row cost + 1 s "
              f"({'met' if fixed_ok else 'NOT met'}). Bound now: {biggest[0]} "
              f"({biggest[1] / per_frame:.0%} of a png8 frame), then the other rows of the "
              "profile; the job stays CPU bound (one frame per core)."]
    return lines


def fit_section(body):
    """SMPL fitted back to maps, beside lsq and DenseBody's resample on the same maps."""
    from densebody_addon.core import fit, posmap, uvmap
    from densebody_addon.core.lbs import rodrigues
    model = body.model()
    rng = np.random.default_rng(31)
    n = 4
    pose = rng.normal(size=(n, 72)) * 0.3
    pose[:, :3] = rng.normal(size=(n, 3)) * 1.2
    betas = rng.normal(size=(n, 10))
    frames = model.forward(pose, betas, dtype=np.float64).vertices
    lines = ["## SMPL fitted back to maps (`fit.fit_maps`), millimetres", "",
             f"{n} posed and shaped frames of the real-size body (any heading), maps as in the "
             "resample table; the fit starts from its built-in guess (lsq, Procrustes, joint "
             "chain). Pose error: mean over joints of the angle between fitted and true local "
             "rotations; betas: largest error of the 10.", "",
             "| size | maps | fit mean | fit max | lsq mean | densebody mean | pose error (deg) | "
             "betas error | s/map |", "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    floors = {}
    for size in (128, 256, 512):
        t = uvmap.UVTemplate(body.texcoords, body.faces_vt, body.faces, body.vt_to_v,
                             len(body.v_template), rest_vertices=body.v_template)
        t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, size, 4, "extend"))
        exact = np.ascontiguousarray(t.position_map(frames, size))
        enc = t.position_map(frames, size, encoding="bbox")
        noise = np.random.default_rng(size).normal(size=exact.shape)
        variants = {"float": exact, "png16": enc.quantized(16), "png8": enc.quantized(8),
                    "noise 2 mm": exact + 0.002 * noise, "noise 5 mm": exact + 0.005 * noise}
        for name, maps in variants.items():
            start = time.perf_counter()
            res = fit.fit_maps(model, t, maps, size)
            per_map = (time.perf_counter() - start) / n
            err = np.linalg.norm(res.vertices - frames, axis=2) * 1000
            lsq = np.linalg.norm(t.resample(maps, size) - frames, axis=2).mean() * 1000
            dense = np.linalg.norm(t.resample(maps, size, method="densebody") - frames,
                                   axis=2).mean() * 1000
            ra, rb = rodrigues(res.pose.reshape(-1, 3)), rodrigues(pose.reshape(-1, 3))
            angle = np.degrees(np.arccos(np.clip(
                (np.einsum("jab,jab->j", ra, rb) - 1) / 2, -1, 1))).mean()
            lines.append(f"| {size} | {name} | {err.mean():.3f} | {err.max():.2f} | {lsq:.3f} | "
                         f"{dense:.1f} | {angle:.3f} | {np.abs(res.betas - betas).max():.3f} | "
                         f"{per_map:.2f} |")
            floors[(size, name)] = (err.mean(), per_map)
    # convergence from the built-in guess on wide poses, any heading
    t = uvmap.UVTemplate(body.texcoords, body.faces_vt, body.faces, body.vt_to_v,
                         len(body.v_template), rest_vertices=body.v_template)
    t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, 256, 4, "extend"))
    wide_n, sigma = 200, 0.002
    rng = np.random.default_rng(77)
    wide = rng.normal(size=(wide_n, 72)) * 0.5
    quat = rng.normal(size=(wide_n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    vec = np.linalg.norm(quat[:, 1:], axis=1, keepdims=True)
    wide[:, :3] = quat[:, 1:] / np.maximum(vec, 1e-12) * 2 * np.arctan2(vec, quat[:, :1])
    wide_betas = rng.normal(size=(wide_n, 10))
    truth = model.forward(wide, wide_betas, dtype=np.float64).vertices
    reached, errors = 0, []
    start = time.perf_counter()
    for a in range(0, wide_n, 20):
        maps = np.ascontiguousarray(t.position_map(truth[a:a + 20], 256))
        maps = maps + sigma * rng.normal(size=maps.shape)
        res = fit.fit_maps(model, t, maps, 256)
        reached += int(np.sum(res.residual < 1.05 * sigma))
        errors += list(np.linalg.norm(res.vertices - truth[a:a + 20], axis=2).mean(axis=1) * 1000)
    wide_time = (time.perf_counter() - start) / wide_n
    errors = np.array(errors)
    lines += ["", f"Convergence: {wide_n} poses drawn wider than Human3.6M's (joint axis-angles "
              f"N(0, 0.5), headings uniform over all rotations, betas N(0, 1)), 2 mm noise at "
              f"256: the residual reached the noise level (rms < 1.05 x 2 mm) on {reached} "
              f"({reached / wide_n:.1%}); mean vertex error median {np.median(errors):.2f} mm, "
              f"99th percentile {np.percentile(errors, 99):.2f} mm, worst {errors.max():.1f} mm; "
              f"{wide_time:.2f} s a map (batches of 20, one process)."]
    # throughput on a batch, against the textbook fit (exact Jacobian, same start), same maps
    from baseline_fit import textbook_fit
    batch = 20
    rng = np.random.default_rng(5)
    bpose = rng.normal(size=(batch, 72)) * 0.3
    bpose[:, :3] = rng.normal(size=(batch, 3)) * 1.2
    bverts = model.forward(bpose, rng.normal(size=(batch, 10)), dtype=np.float64).vertices
    bmaps = np.ascontiguousarray(t.position_map(bverts, 256))
    bmaps = bmaps + 0.005 * rng.normal(size=bmaps.shape)
    fit.fit_maps(model, t, bmaps[:2], 256)                       # lookups, resamplers made
    speed = {}
    for label, call in (("ours, 1 process", lambda: fit.fit_maps(model, t, bmaps, 256).vertices),
                        ("ours, 2 workers", lambda: fit.fit_maps(model, t, bmaps, 256,
                                                                  workers=2).vertices),
                        ("textbook LM (exact Jacobian)",
                         lambda: textbook_fit(model, t, bmaps[:4], 256))):
        count = 4 if label.startswith("textbook") else batch
        times = []
        for _ in range(2):
            start = time.perf_counter()
            fitted = call()
            times.append(time.perf_counter() - start)
        err = np.linalg.norm(fitted - bverts[:count], axis=2).mean() * 1000
        speed[label] = (count / min(times), err)
    base = speed["textbook LM (exact Jacobian)"][0]
    lines += ["", f"Throughput at 256, 5 mm noise, a batch of {batch} maps (best of 2; the "
              "textbook fit on 4 of them):", "",
              "| fit | maps/s | x textbook | mean error (mm) |", "|---|---:|---:|---:|"]
    for label, (rate, err) in speed.items():
        lines.append(f"| {label} | {rate:.2f} | {rate / base:.1f} | {err:.3f} |")
    batch_rate = speed["ours, 2 workers"][0]
    e5, t5 = floors[(256, "noise 5 mm")]
    e8, _ = floors[(256, "png8")]
    lines += ["", f"Goals at 256: 5 mm noise <= 1 mm mean ({e5:.2f}: "
              f"{'met' if e5 <= 1 else 'NOT met'}); png8 <= 0.5 mm ({e8:.2f}: "
              f"{'met' if e8 <= 0.5 else 'NOT met'}); >= 10 maps/s ({batch_rate:.1f} maps/s, a "
              f"batch of {batch} on 2 workers: {'met' if batch_rate >= 10 else 'NOT met'}); "
              "one map under a second "
              f"({t5:.2f} s: {'met' if t5 < 1 else 'NOT met'}); converges on >= 99% of wide "
              f"poses ({reached / wide_n:.1%}: {'met' if reached >= 0.99 * wide_n else 'NOT met'})."]
    return lines


def densebody_resample_section(body, size=256, frames=4):
    """DenseBody's own resample (uv_map_generator.resample, rewritten here from its rules,
    loops and all) on the job's --layout densebody maps, against ours (lsq)."""
    from densebody_addon.core.densebody_template import block_fill, their_blocks
    t = _template_with_lookups(body, (size,))
    truth = _posed_frames(body, frames, seed=7)
    enc = t.position_map(truth, size, encoding="bbox")
    maps = np.array(enc.maps).reshape(frames, size * size, 3)
    pix, owner = block_fill(t, size)        # what the job adds for DenseBody's empty blocks
    without = int((~t.mask(size).reshape(-1)[their_blocks(t.texcoords, size)].any(1)).sum())
    maps[:, pix] = (truth[:, owner] - enc.offset[:, None]) / enc.scale[:, None]
    maps = maps.reshape(frames, size, size, 3)
    # uint8(m * 255); the file's B, G, R are x, y, z: cv2.imread's array holds them in order
    stored = np.floor(maps * 255 + 1e-4) / 255
    tex = np.stack([1 - t.texcoords[:, 1].astype(float), t.texcoords[:, 0]], 1).astype(np.float32)
    vts = np.floor(tex * np.array([[size - 1, size - 1]])).astype(np.int64)
    v_to_vt = [set() for _ in range(t.num_vertices)]
    for f, ft in zip(t.faces.tolist(), t.vt_faces.tolist()):
        for v, vt in zip(f, ft):
            v_to_vt[v].add(vt)

    def theirs(uv_map):
        vt_3d, empty = [None] * len(vts), 0
        for i in range(len(vts)):
            for r, c in ((vts[i, 0], vts[i, 1]), (vts[i, 0], vts[i, 1] + 1),
                         (vts[i, 0] + 1, vts[i, 1]), (vts[i, 0] + 1, vts[i, 1] + 1)):
                if uv_map[r, c].max() > 0:
                    vt_3d[i] = uv_map[r, c]          # the last filled pixel of the block
            if vt_3d[i] is None:                     # np.stack would raise here
                vt_3d[i], empty = np.full(3, np.nan), empty + 1
        vt_3d = np.stack(vt_3d)
        return np.array([np.mean(vt_3d[list(s)], axis=0) for s in v_to_vt]), empty

    errs, empties, start = [], 0, time.perf_counter()
    for k in range(frames):
        got, empty = theirs(stored[k])
        empties += empty
        decoded = enc.offset[k] + got * enc.scale[k]
        errs.append(np.linalg.norm(decoded - truth[k], axis=1) * 1000)
    t_theirs = (time.perf_counter() - start) / frames
    err = np.array(errs)
    q = enc.quantized(8)
    t.resample(q, size, "lsq")                  # the factorisation, once per template and size
    start = time.perf_counter()
    ours = t.resample(q, size, "lsq")
    t_ours = (time.perf_counter() - start) / frames
    e_ours = np.linalg.norm(ours - truth, axis=2) * 1000
    ok = np.isfinite(err)
    return ["## DenseBody's resample on --layout densebody maps, millimetres", "",
            f"{frames} posed frames of the real-size body at {size}: 8-bit, per-mesh box, B, G, "
            "R, truncated (the job's densebody maps). DenseBody's resample: floor pixel of "
            "((1 - v)(H - 1), u(W - 1)) and its 2x2 block, the last filled pixel, averaged "
            "over a vertex's UV vertices (its Python loops); ours: lsq (the default). The "
            f"job adds {len(pix)} pixels off its mask for the {without} UV vertices whose block "
            "would be empty (DenseBody's loop stops there).", "",
            "| resample | mean | median | max | UV vertices with an empty block | s/map |",
            "|---|---:|---:|---:|---:|---:|",
            f"| DenseBody's | {np.nanmean(err):.2f} | {np.nanmedian(err):.2f} | "
            f"{np.nanmax(err):.1f} | {empties // frames} of {len(vts)} "
            f"({'it raises' if empties else 'none'}; {without} without the fill) | "
            f"{t_theirs:.3f} |",
            f"| ours (lsq) | {e_ours.mean():.2f} | {np.median(e_ours):.2f} | {e_ours.max():.1f} "
            f"| - | {t_ours:.3f} |", "",
            f"Ours is {np.nanmean(err) / e_ours[ok].mean():.1f}x more accurate (mean)." if
            ok.all() else "", ""]


SECTIONS = {"dataset": dataset_section, "fit": fit_section, "files": model_files_section, "lbs": lbs_section, "template": template_section, "maps": maps_speed_section,
            "accuracy": accuracy_section, "densebody": densebody_resample_section}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=None)
    parser.add_argument("--only", nargs="*", choices=sorted(SECTIONS))
    parser.add_argument("--lbs-json", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--no-baseline", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    body = synthetic.make_body(seed=0)
    if args.lbs_json:
        import json
        print(json.dumps(lbs_figures(body, with_baseline=not args.no_baseline)))
        return
    lines = ["# Benchmarks", "", f"Machine: {machine()}.",
             f"Date: {datetime.date.today().isoformat()}. Produced by `make bench`.", ""]
    for name in args.only or SECTIONS:
        section = SECTIONS[name](body)
        print("\n".join(section), flush=True)
        lines += section + [""]
    if args.out:
        notes = os.path.join(ROOT, "bench", "NOTES.md")
        if os.path.exists(notes):
            lines += open(notes).read().splitlines()
        with open(args.out, "w") as fh:
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
