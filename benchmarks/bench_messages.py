"""What checking and serialising a targets message costs, on this machine.

    python benchmarks/bench_messages.py [--frames 3] [--rounds 300]

The embedded default's pipeline poses ``--frames`` simulated tea frames (before any
clock starts); their ``harvestd.targets/1`` messages are then validated, encoded and
decoded ``--rounds`` times each by ``service.messages`` (the schema's compiled check;
jsonschema only for an invalid message's error), and validated by jsonschema's own
validator of the same schema for comparison. Prints ms per message and the ratio.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jsonschema

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.core import Pipeline  # noqa: E402
from service.config import load  # noqa: E402
from service.messages import decode, encode, schema, validate  # noqa: E402
from sim_drivers.camera import SimCamera  # noqa: E402


def per_message_ms(f, msgs: list, rounds: int) -> float:
    t0 = time.perf_counter()
    for _ in range(rounds):
        for m in msgs:
            f(m)
    return (time.perf_counter() - t0) / rounds / len(msgs) * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=300)
    args = ap.parse_args(argv)
    cfg = load(None)
    pipeline = Pipeline(cfg.pipeline)
    cam = SimCamera(profile="tea", seed=0, realtime=False)
    msgs = [
        pipeline.process(cam.frame_at(k)).to_message(cfg.robot, cfg.camera.name, 0)
        for k in range(args.frames)
    ]
    s = schema("harvestd.targets/1")
    plain = jsonschema.validators.validator_for(s)(s)
    payloads = [encode(m) for m in msgs]
    n = sum(len(m["targets"]) for m in msgs) / len(msgs)
    compiled = per_message_ms(validate, msgs, args.rounds)
    reference = per_message_ms(plain.validate, msgs, max(args.rounds // 5, 1))
    print(f"harvestd.targets/1 of the embedded default, {n:.0f} targets a message, {len(payloads[0])} bytes")
    print(f"  validate (compiled check)   {compiled:7.3f} ms")
    print(
        f"  jsonschema's own validator  {reference:7.3f} ms  ({reference / compiled:.1f}x the compiled check)"
    )
    print(f"  encode (validate + JSON)    {per_message_ms(encode, msgs, args.rounds):7.3f} ms")
    it = iter(payloads * args.rounds)
    decoded = per_message_ms(lambda _: decode(next(it)), payloads, args.rounds)
    print(f"  decode (JSON + validate)    {decoded:7.3f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
