#!/usr/bin/env python3
"""How far a flat stands out of the strain noise at best: the oracle's Δχ² of each landing.

A matched filter that knew the flat's impact exactly (its shape and landing) would lower
χ² by the strike's strain energy over the noise's variance, Σ_points Σ_rows d² / σ², with
d the strain of the flat wheel's train less its round twin's, both noise-free. No
estimator does better on average; the station asks Δχ² 25 of one landing, or 30 of two
a turn apart, to keep round wheels free of flats (docs/estimator.md). σ is measured as
the spread of a noisy pass less its noise-free twin.

    benches/flat-snr.py FLAT.mcap ROUND.mcap NOISY_ROUND.mcap [left|right]

e.g., for a 30 mm flat on the flat wagon at 35 m/s (fixtures/trains/flat-wagon.toml with
its flat's length_m set to 0.030, and a copy without its [[vehicles.defects]]):

    railwim simulate --train flat30.toml --layout fixtures/layouts/wheel-condition.toml \\
      --speed 35 --rate 10000 --cutoff 1500 --out flat.mcap
    railwim simulate --train round.toml ... --out round.mcap
    railwim simulate --train round.toml ... --noise --seed 1 --out noisy.mcap

The three at one speed (the noisy pass only sets σ, and is trimmed to the others).

Needs python3 with numpy and mcap (pip install numpy mcap).
"""
import json
import sys

import numpy as np
from mcap.reader import make_reader


def channels(path, side):
    out = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.startswith("/strain") and channel.topic.endswith(side):
                out.setdefault(channel.topic, []).append(json.loads(message.data)["samples"])
    return {k: np.concatenate([np.asarray(s) for s in v]) for k, v in out.items()}


def main():
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    side = sys.argv[4] if len(sys.argv) > 4 else "left"
    flat, round_, noisy = (channels(p, side) for p in sys.argv[1:4])
    if not (set(flat) == set(round_) == set(noisy)) or not round_:
        sys.exit("the three recordings must have the same strain channels")
    n = min(len(x) for p in (flat, round_, noisy) for x in p.values())
    sigma2 = np.mean([np.var(noisy[k][:n] - round_[k][:n]) for k in round_])
    energy = np.sum([(flat[k][:n] - round_[k][:n]) ** 2 for k in round_], axis=0)
    # The landings: runs of rows where the strike's strain shows, 20 ms apart at least.
    rows = np.flatnonzero(energy > 1e-3 * energy.max())
    landings = np.split(rows, np.flatnonzero(np.diff(rows) > 200) + 1)
    print(f"noise sigma {np.sqrt(sigma2):.2f} microstrain ({side} rail)")
    for run in landings:
        a, b = max(run[0] - 50, 0), run[-1] + 50
        print(f"  landing at row {run[0]:6d}: oracle dchi2 {energy[a:b].sum() / sigma2:7.1f}")


if __name__ == "__main__":
    main()
