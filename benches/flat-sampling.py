#!/usr/bin/env python3
"""How a flat's strike reads through a site's chain by how its samples are taken.

A cell of the flat map holds ΔQ(t) at the map's rate, each sample the contact force's mean
over its own period (the model's record). A site at a lower rate (10 kHz) records each
row's period mean too. This script takes a cell, laid on the rows at ten phases, and
gives the peak of ΔQ through the site's Butterworth chain (the station's
`Butterworth2`, bilinear, from steady state on the static load):
- at the map's own rate;
- from point samples of the cell at the rows' instants (linear between its samples),
  as the estimator took the flat's force before stop 37;
- from the rows' period means of the cell (each map sample weighted by the share of its
  period a row covers), as the truth and `ImpactShape::period_mean` take it.

    benches/flat-sampling.py FLAT.map LENGTH_MM SPEED_MPS [LOAD_INDEX] [RATE_HZ] [CUTOFF_HZ]
    benches/flat-sampling.py --truth PASS.mcap [CUTOFF_HZ]

FLAT.map is the JSON a station writes (`<data.dir>/flat.map`, or `railwim estimate
--wheel-forces --flat-map FLAT.map`); LENGTH_MM and SPEED_MPS must be on its grid;
LOAD_INDEX picks its static load (default 0, the lightest); RATE_HZ and CUTOFF_HZ default
to the wheel-condition site's 10000 and 1500. E.g. `benches/flat-sampling.py flat.map 100
35` gives, on the shipped grid, ΔQ 117.2 kN at 20 kHz, 106.1–121.6 kN from instants and
104.3–113.1 kN from period means.

With --truth, a simulated pass's flat wheels instead: each landing's ΔQ peak through the
chain at the truth's own rate (its `/truth` wheel forces), to set beside the map's cell at
that rate. E.g. the demo's flat wagon, `fixtures/trains/flat-wagon.toml`, empty (its two
`payload` lines removed) and its flat's `length_m` set to 0.100, as empty100.toml:
`railwim simulate --train empty100.toml --layout fixtures/layouts/wheel-condition.toml
--speed 35 --rate 20000 --unfiltered --out pass.mcap` gives 119.8, 121.3, 121.8 and 122.6
kN on a static 24.8 kN; with 0.030 at 20 m/s, 22.8, 22.9, 22.5 and 22.6 kN.

Needs python3 with numpy, and mcap for --truth (pip install numpy mcap).
"""

import json
import math
import sys

import numpy as np


def butterworth2(fc, fs):
    """The station's 2nd-order Butterworth low-pass (`model::measurement::Butterworth2`)."""
    if not 0.0 < fc / (0.5 * fs) < 1.0:
        sys.exit(f"a cut-off of {fc:g} Hz is no low-pass at {fs:g} Hz")
    k = math.tan(math.pi * fc / fs)
    s2 = math.sqrt(2.0)
    n = 1.0 + s2 * k + k * k
    b = (k * k / n, 2.0 * k * k / n, k * k / n)
    a = (2.0 * (k * k - 1.0) / n, (1.0 - s2 * k + k * k) / n)
    return b, a


def chain(x, fs, fc):
    """x through the chain, from the steady state of its first sample."""
    (b0, b1, b2), (a1, a2) = butterworth2(fc, fs)
    z2 = (b2 - a2) * x[0]
    z1 = (b1 - a1) * x[0] + z2
    y = np.empty_like(x)
    for i, xi in enumerate(x):
        yi = b0 * xi + z1
        z1 = b1 * xi - a1 * yi + z2
        z2 = b2 * xi - a2 * yi
        y[i] = yi
    return y


def period_mean(dq, rate, t, period):
    """The mean of ΔQ over `period` s centred `t` s after the cell's first sample."""
    c, half = t * rate, 0.5 * period * rate
    a, b = c - half, c + half
    total = 0.0
    # The last sample is dropped, as `ImpactShape::period_mean` drops it.
    for k in range(max(0, math.floor(a + 0.5)), min(len(dq) - 1, math.ceil(b + 0.5))):
        total += max(0.0, min(b, k + 0.5) - max(a, k - 0.5)) * dq[k]
    return total / (b - a)


def truth(path, fc):
    """Each flat wheel's landings in a simulated pass, through the chain."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        t = next(json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/truth"]))
    wf = t["wheel_forces"]
    fs = wf["sample_rate_hz"]
    flat = {(k + 1, side) for k, a in enumerate(t["axles"]) for d in a.get("defects") or []
            if d.get("flats") for side in [d["side"]]}
    for w in wf["wheels"]:
        if (w["axle"], w["side"]) not in flat:
            continue
        st = w["static_n"]
        y = chain(np.array(w["samples_n"]), fs, fc)
        # Landings: the chain's highest peaks 15 % over static, 20 ms apart.
        peaks = [k for k in range(1, len(y) - 1)
                 if y[k] >= y[k - 1] and y[k] >= y[k + 1] and y[k] > 1.15 * st]
        kept = []
        for k in sorted(peaks, key=lambda k: -y[k]):
            if all(abs(k - j) > 0.02 * fs for j in kept):
                kept.append(k)
        dq = ", ".join(f"{(y[k] - st) / 1e3:.1f}" for k in sorted(kept))
        print(f"axle {w['axle']} {w['side']}, static {st / 1e3:.1f} kN, at {fs:g} Hz through "
              f"{fc:g} Hz: landings' ΔQ peaks {dq} kN")


def main():
    if len(sys.argv) >= 3 and sys.argv[1] == "--truth":
        truth(sys.argv[2], float(sys.argv[3]) if len(sys.argv) > 3 else 1500.0)
        return
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    m = json.load(open(sys.argv[1]))
    mm, v = float(sys.argv[2]), float(sys.argv[3])
    pi = int(sys.argv[4]) if len(sys.argv) > 4 else 0
    fs = float(sys.argv[5]) if len(sys.argv) > 5 else 10_000.0
    fc = float(sys.argv[6]) if len(sys.argv) > 6 else 1500.0
    spec, loads = m["spec"], m["statics_n"]
    lengths, speeds = spec["lengths_mm"], spec["speeds"]
    if mm not in lengths or v not in speeds or not 0 <= pi < len(loads):
        sys.exit(f"{sys.argv[1]}: no cell at {mm} mm, {v} m/s, load {pi}: lengths "
                 f"{lengths}, speeds {speeds}, {len(loads)} loads")
    cell = m["cells"][(lengths.index(mm) * len(speeds) + speeds.index(v)) * len(loads) + pi]
    dq, rate, p = np.array(cell["dq"]), spec["rate_hz"], loads[pi]
    tt = np.arange(len(dq)) / rate
    h = 1.0 / fs
    point, mean = [], []
    for phase in np.linspace(0.0, h, 10, endpoint=False):
        rows = np.arange(phase + h, tt[-1] - h, h)
        at = np.interp(rows, tt, dq)
        boxed = np.array([period_mean(dq, rate, r, h) for r in rows])
        point.append(chain(p + at, fs, fc).max() - p)
        mean.append(chain(p + boxed, fs, fc).max() - p)
    own = chain(p + dq, rate, fc).max() - p
    print(f"{mm:g} mm at {v:g} m/s, static {p / 1e3:.1f} kN, through {fc:g} Hz: "
          f"ΔQ peaks {own / 1e3:.1f} kN at the map's {rate:g} Hz; at {fs:g} Hz over ten "
          f"phases {min(point) / 1e3:.1f}–{max(point) / 1e3:.1f} kN from instants, "
          f"{min(mean) / 1e3:.1f}–{max(mean) / 1e3:.1f} kN from period means")


if __name__ == "__main__":
    main()
