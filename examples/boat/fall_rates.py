"""Fall counts of a boat checkpoint's network at given margins, on fresh noise.

    PYTHONPATH=examples/boat python examples/boat/fall_rates.py CKPT 0.005 0.0075 0.01 0.015

For each margin, 20,000 shielded episodes of each controller (edge, random) at
threshold 0.99, from the rollouts hook's starts (seed 99), with gusts from a generator
of the simulator's own (seed 12345) and controllers drawing from seed 7: noise that
neither the calibration's draws (seeds 0 and 2) nor `evaluate`'s (seed 1) chose. It
prints ``margin M edge F/N random F/N`` per margin: the figures of docs/SYSTEMS.md
("Stochastic systems") and docs/SHIELD.md (the calibration rule). 0 falls in 20,000
episodes bounds a fall rate per episode below about 0.00015 (95% confidence).
"""

import argparse

import numpy as np
from boat_hooks import UnseededBoat

from trainer import load_checkpoint
from trainer.closed_loop import CONTROLLERS, shielded_rollouts

EPISODES = 20_000
THRESHOLD = 0.99


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("margins", nargs="+", type=float)
    args = parser.parse_args()
    ck = load_checkpoint(args.checkpoint)
    est = ck.estimator()
    # One simulator for every margin and controller, as the figures were measured: each
    # run draws on from where the last one left its generator, so no two share gusts.
    sim = UnseededBoat(ck.spec, seed=12345)
    for margin in args.margins:
        shielded = est.with_margin(margin, THRESHOLD)
        out = []
        for name, controller in CONTROLLERS.items():
            stats = shielded_rollouts(shielded, sim, controller,
                                      sim.sample_starts(EPISODES, np.random.default_rng(99)),
                                      THRESHOLD, np.random.default_rng(7))
            out.append(f"{name} {stats.falls}/{EPISODES}")
        print("margin", margin, *out, flush=True)


if __name__ == "__main__":
    main()
