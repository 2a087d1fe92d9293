"""The dataset job: a Human3.6M-style annot.h5 -> one UV position map per image + annot_convert.npy.

    python blender_scripts/bake_dataset.py --annot annot.h5 --smpl MODEL
        (--template T.npz | --fbx SMPL.fbx) --out OUT [--size 256] [--format png8|png16|exr|npy]
        [--encoding bbox|fixed|float] [--align image|none] [--mesh] [--shard K/N]
        [--workers N] [--limit N] [--uv-layer NAME] [--layout densebody] [--images DIR]
        [--engine lookup|blender] [--quiet]
    python blender_scripts/bake_dataset.py --merge OUT      # after the shards of a job array
    python blender_scripts/bake_dataset.py --demo OUT [--limit N]
    blender -b --python-exit-code 1 -P blender_scripts/bake_dataset.py -- (the same arguments)

Kill it at any moment and run the same command again: it goes on where it stopped, and OUT
ends byte for byte as an uninterrupted run leaves it (the *.log files aside). The job itself
is the package ``densebody_addon.job`` (``python -m densebody_addon.job`` is the same command).
"""
import sys

try:
    # Ctrl-C is held back until the job can act on it (an interrupt inside an import can
    # crash the process); densebody_addon.job.cli.main lets it through.
    import signal
    signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT])
except KeyboardInterrupt:
    print("interrupted; run the same command again to go on", file=sys.stderr)
    sys.exit(130)
import os  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from densebody_addon.job.cli import exit_process, main  # noqa: E402

if __name__ == "__main__":
    exit_process(main())
