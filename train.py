"""Train one stage: ``python train.py --stage pointnet|coarse|fine [--config F[:SIZE]]
[--config.key=value ...] [--workdir W] [--data DIR] [--resume]``.

With only ``--stage coarse`` it trains the ``mambaplace`` model on the synthetic ``small`` city
(generated once into the cache dir), evaluates it, and writes everything under ``runs/``.
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="train.py", description=__doc__.splitlines()[0])
    p.add_argument("--stage", required=True, choices=["pointnet", "coarse", "fine"])
    p.add_argument("--config", default="configs/mambaplace.py",
                   help="config file, optionally with a size: configs/text2loc.py:paper")
    p.add_argument("--workdir", default=None, help="default: runs/<family>-<size>")
    p.add_argument("--data", default=None, help="dataset directory (default: synthetic city)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    args, rest = p.parse_known_args(argv)
    bad = [r for r in rest if not r.startswith("--config.")]
    if bad:
        p.error(f"unrecognized arguments: {' '.join(bad)}")

    from mambaplace_jax import config as cfg
    from mambaplace_jax.data.store import DataError
    from mambaplace_jax.errors import UserError, one_line
    from mambaplace_jax.train import loop

    try:
        config = cfg.apply_overrides(cfg.load_config_file(args.config),
                                     [r[len("--config."):] for r in rest])
        if args.data:
            config.data.dir = args.data
        workdir = args.workdir or f"runs/{config.model.family}-{config.size}"
        print(f"work dir: {workdir}", flush=True)
        loop.train_and_evaluate(config, workdir, args.stage, resume=args.resume)
    except (cfg.ConfigError, UserError, DataError, FileNotFoundError, FileExistsError,
            PermissionError) as e:
        print(f"train.py: error: {one_line(e)}", file=sys.stderr)
        return 2
    except loop.TrainingError as e:
        print(f"train.py: {e}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
