"""Demo on the built-in synthetic body: write it in the official SMPL layouts and summarise.

    python blender_scripts/demo.py --out demo_output
    blender -b -P blender_scripts/demo.py -- --out demo_output
"""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from densebody_addon.cli_util import script_argv  # noqa: E402
from densebody_addon.core import smpl, synthetic  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="demo_output", help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(script_argv(argv))
    os.makedirs(args.out, exist_ok=True)
    start = time.perf_counter()
    body = synthetic.make_body(seed=args.seed)
    files = {
        "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl": synthetic.write_basic_model_pkl,
        "neutral_smpl_with_cocoplus_reg.pkl": synthetic.write_hmr_pkl,
        "SMPL_NEUTRAL.npz": synthetic.write_smplx_npz,
    }
    for name, writer in files.items():
        writer(body, os.path.join(args.out, name))
    body.model().save_npz(os.path.join(args.out, "synthetic_smpl.npz"))
    print(f"synthetic SMPL body (seed {args.seed}) written to {args.out}/ "
          f"in {time.perf_counter() - start:.1f} s")
    for name in list(files) + ["synthetic_smpl.npz"]:
        path = os.path.join(args.out, name)
        model = smpl.load_model(path)
        extra = ", ".join(sorted(model.regressors)) or "-"
        print(f"  {name:45s} {os.path.getsize(path) / 1e6:6.1f} MB  V={model.num_vertices} "
              f"F={len(model.faces)} J={model.num_joints} betas={model.num_betas} "
              f"extra regressors: {extra}")
    height = float(body.v_template[:, 1].max() - body.v_template[:, 1].min())
    print(f"  mesh: {len(body.polygons)} polygons ({sum(len(p) == 4 for p in body.polygons)} quads), "
          f"{len(body.texcoords)} UV vertices in {len(body.chart_names)} charts, "
          f"height {height:.2f} m")


if __name__ == "__main__":
    main()
