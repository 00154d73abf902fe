"""``python -m training <stage> [--key=value ...]``, or ``python -m training all [--preset=smoke|full|paper]
[--from=STAGE] [--ship=true|false]``; ``python -m training <stage> --help`` lists a stage's options."""

from __future__ import annotations

import importlib
import sys

#: stage -> (module, config class, function): the function runs the config built from ``--key=value`` args
CONFIGURED = {
    "space": ("training.space", "SpaceConfig", "run"),
    "augment": ("training.augment.pipeline", "AugmentConfig", "run"),
    "render": ("training.dataset", "RenderConfig", "run"),
    "train-branch": ("training.train", "BranchConfig", "run_branch"),
    "extract-features": ("training.train", "FeatureConfig", "run_features"),
    "train-joint": ("training.train", "JointConfig", "run_joint"),
    "evaluate": ("training.evaluate", "EvalConfig", "run"),
    "layout": ("training.layout", "LayoutConfig", "run"),
    "ship": ("training.pipeline", "ShipConfig", "run_ship"),
}
STAGES = (*CONFIGURED, "all")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in STAGES:
        print(__doc__)
        print("stages:", ", ".join(STAGES))
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    stage, args = argv[0], argv[1:]
    if "-h" in args or "--help" in args:
        if stage == "all":
            from training import pipeline

            print(pipeline.__doc__)
        else:
            from training.config import config_help

            module, config, _ = CONFIGURED[stage]
            print(f"python -m training {stage}: {config_help(getattr(importlib.import_module(module), config))}")
        return 0
    from training.config import single_process_refusal

    why = single_process_refusal(stage)
    if why:
        print(f"training {stage}: {why}", file=sys.stderr)
        return 2
    import signal

    from shapemask_studio.core.errors import ShapeMaskError

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    # A SIGTERM (a job manager, `kill`) is taken as a Ctrl-C: training stops at a step and saves (StopRequest),
    # any other stage ends with the one line a Ctrl-C gives it.
    old_term = signal.signal(signal.SIGTERM, interrupt)
    try:
        if stage in CONFIGURED:
            from training.config import parse_overrides

            module, config, fn = CONFIGURED[stage]
            mod = importlib.import_module(module)
            getattr(mod, fn)(parse_overrides(getattr(mod, config), args))
        else:
            from training.pipeline import run_all

            run_all(args)
    except (ShapeMaskError, OSError) as exc:  # a missing or unreadable input: say which, not a traceback
        what = f"{exc.strerror}: {exc.filename}" if isinstance(exc, OSError) and exc.filename else str(exc)
        print(f"training {stage}: error: {what}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"training {stage}: interrupted: run the same command again to go on from what it saved",
              file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, old_term if old_term is not None else signal.SIG_DFL)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
