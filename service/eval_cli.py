"""What the simulator benchmarks share (``harvestd eval tea``, ``flower``, ``corn``): a
segmenter that gives the instances it is set to, the scene options of flower's and
corn's commands, and their runner (a one-line error and exit 2 for a bad argument, JSON
or tables)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import Any


class FixedSegmenter:
    """Gives the instances it is set to for the frame being processed: the simulator's
    masks, or one segmenter run shared by several pipelines."""

    def __init__(self) -> None:
        self.instances: list = []

    def segment(self, color: Any, depth_m: Any) -> list:
        return list(self.instances)


def add_scene_options(
    p: argparse.ArgumentParser, *, seed: int, scenes: int, scene_help: str, grabcut: str
) -> None:
    """``--seed``, ``--scenes``, ``--masks``, ``--segmenter``, ``--sensor``, ``--config``,
    ``--scene`` and ``--json`` on a benchmark's sub-command (``grabcut``: what GrabCut's
    masks stand for, in the ``--segmenter`` help)."""
    p.add_argument("--seed", type=int, default=seed, metavar="S", help=f"first scene seed ({seed})")
    p.add_argument("--scenes", type=int, default=scenes, metavar="N", help=f"scenes ({scenes})")
    p.add_argument("--masks", choices=("gt", "model"), default="gt", help="ground-truth or segmenter masks")
    p.add_argument(
        "--segmenter",
        choices=("configured", "yolo", "grabcut"),
        default="configured",
        help="with --masks model: the config's segmenter (default), the bundled YOLO-seg, or GrabCut "
        f"on its boxes{grabcut}",
    )
    p.add_argument("--sensor", default="d405", help="simulated sensor model (d405)")
    p.add_argument(
        "--config", default=None, metavar="FILE", help="service config whose pipeline section to use"
    )
    p.add_argument("--scene", default=None, metavar="FILE", help=scene_help)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")


def run_benchmark(
    name: str,
    args: argparse.Namespace,
    make: Callable[..., Any],
    run: Callable[[Any, Any], dict[str, Any]],
    format_tables: Callable[[dict[str, Any]], str],
    private: str,
) -> int:
    """Build the benchmark with ``make(**the scene options)``, run it and print its report
    (without its ``private`` key); 0, or 2 with a one-line error naming ``harvestd eval
    name`` for a bad argument."""
    from drivers.errors import ConfigError
    from sim_drivers.scene import load_scene_file

    log = None if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
    try:
        b = make(
            scene=load_scene_file(args.scene) if args.scene else {},
            seed=args.seed,
            scenes=args.scenes,
            masks=args.masks,
            segmenter=args.segmenter,
            sensor=args.sensor,
            config=args.config,
        )
        report = run(b, log)
    except (ValueError, ConfigError) as e:
        print(f"harvestd eval {name}: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    report.pop(private)
    print(json.dumps(report) if args.json else format_tables(report))
    return 0
