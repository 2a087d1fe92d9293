"""``python -m densebody_addon.job ...``, ``python .../job/__main__.py ...`` and
``blender -b --python-exit-code 1 -P .../job/__main__.py -- ...``: the dataset job."""
import sys

try:
    # Ctrl-C waits until the job can act on it (an interrupt inside an import, bpy's above
    # all, can crash the process): held back here, let through by cli.main.
    import signal
    signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT])
except KeyboardInterrupt:
    print("interrupted; run the same command again to go on", file=sys.stderr)
    sys.exit(130)
import os  # noqa: E402

if __package__ in (None, ""):    # run as a file: the package's parent folder goes on the path
    _here = os.path.dirname(os.path.abspath(__file__))
    if sys.path and os.path.abspath(sys.path[0] or ".") == _here:
        sys.path.pop(0)          # this folder's modules must not shadow top-level ones
    _package = os.path.dirname(_here)
    sys.path.insert(0, os.path.dirname(_package))
    import importlib
    _cli = importlib.import_module(os.path.basename(_package) + ".job.cli")
    main, exit_process = _cli.main, _cli.exit_process
else:
    from .cli import exit_process, main

exit_process(main())
