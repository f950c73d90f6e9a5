#!/usr/bin/env python3
"""Drives VMAS itself (float64) from set initial states with set action sequences and
writes what it does to `<case>.bin` beside this file, for `sim/tests/vmas_traces.rs`,
which replays the same states and actions through skein's sim under
`env.dynamics = "vmas"` on every CI run, without Python.

Usage (VMAS as `shared/baselines/install.sh` installs it):
    ~/.cache/skein-baseline/venv/bin/python sim/tests/vmas-traces/make_traces.py [--check]

`--check` writes nothing: it regenerates every case in memory and says, per case,
the largest difference from the committed file (0 when VMAS and this script are the
ones that made it). To see whether skein disagrees with a regenerated trace, write it
and run `cargo test -p sim --test vmas_traces`.

Each case is 50 scenes (one VMAS batch) x 100 steps. Per scene and step it records
every agent's centre, velocity, rotation and angular velocity, and (case `lidar`) every
agent's 16 lidar readings. It also runs VMAS a second time from initial centres moved
by 1e-12 m and records, per scene and step, the largest difference of centre and
velocity between the two runs: how much VMAS's own arithmetic amplifies a difference
of that size (contacts are stiff), the bound the Rust test derives its tolerance from.

VMAS runs in float64; its states, lidar readings and gaps are stored rounded to
float32 (VMAS_TRACES_F64=1 stores them in float64 instead, to see skein's differences
below float32's rounding; twice the size, not committed) (at most 3e-7 m off at |x| <= 5 m, against the test's 1e-5), the initial states
in float64 and the actions as the float32 values both simulators are given.

File format: one JSON line (the header: case, VMAS version, world, agents, and the
arrays' names, dtypes and shapes in order), then the arrays, little-endian, C order.
"""

import argparse
import json
import math
import pathlib
import sys

import torch

torch.set_default_dtype(torch.float64)  # before VMAS: float64 tensors throughout

import vmas  # noqa: E402
from vmas.simulator.core import Agent, Landmark, Sphere, World  # noqa: E402
from vmas.simulator.dynamics.diff_drive import DiffDrive  # noqa: E402
from vmas.simulator.sensors import Lidar  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
SCENES, STEPS = 50, 100
PERTURBATION = 1e-12
STORE = "f64" if __import__("os").environ.get("VMAS_TRACES_F64") else "f32"

# The world of configs/paper-vmas.toml: Table 1 (dt, c_d, m, u_max) and VMAS's
# discovery scenario (substeps, collision_force, contact_margin), d = 10 m.
WORLD = dict(dt=0.1, substeps=2, drag=0.25, collision_force=500.0, contact_margin=1e-3, semidim=5.0)
RADIUS, TARGET_RADIUS, MASS = 0.5, 0.25, 1.0
N_RAYS, RANGE_H, RANGE_D = 16, 3.0, 1.5


def f32(t):
    """Rounds to float32 values (kept as float64): skein's actions are f32."""
    return t.to(torch.float32).to(torch.float64)


def case_specs():
    """The cases: agent kinds, whether contacts and targets are on, and how initial
    states and actions are drawn (a seeded torch generator per case)."""
    return {
        "holonomic": dict(kinds="hhh", agents_collide=False, targets=0),
        "diff_drive": dict(kinds="ddd", agents_collide=False, targets=0),
        "walls": dict(kinds="hhd", agents_collide=False, targets=0),
        "contacts": dict(kinds="hhd", agents_collide=True, targets=0),
        "lidar": dict(kinds="hhd", agents_collide=True, targets=3),
    }


def draw(name, spec, g):
    """Initial states [scene][agent][x, y, vx, vy, rot, ang_vel], targets
    [scene][target][x, y] and actions [step][scene][agent][2] of one case."""
    n = len(spec["kinds"])
    u = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
    state = torch.zeros(SCENES, n, 6)
    targets = torch.zeros(SCENES, spec["targets"], 2)
    if name == "walls":
        # Centres 3.5-4.9 m out along random signs: walls and corners within a few steps.
        sign = torch.where(u(SCENES, n, 2) < 0.5, -1.0, 1.0)
        state[..., :2] = sign * (3.5 + 1.4 * u(SCENES, n, 2))
        # Far apart on the same wall is fine: contacts are off in this case.
    elif name in ("contacts", "lidar"):
        # A cluster around a random centre: pairs touch within a few steps.
        # A cluster around a random centre, no two discs overlapping at the start (as
        # after a spawn): pairs touch within a few steps.
        centre = (u(SCENES, 1, 2) * 2 - 1) * 3.0
        for s in range(SCENES):
            while True:
                p = centre[s] + (u(n, 2) * 2 - 1) * 1.2
                if all(float((p[i] - p[j]).norm()) > 2 * RADIUS for i in range(n) for j in range(i + 1, n)):
                    state[s, :, :2] = p
                    break
    else:
        state[..., :2] = (u(SCENES, n, 2) * 2 - 1) * 4.0
    state[..., 2:4] = (u(SCENES, n, 2) * 2 - 1) * 0.4
    for i, k in enumerate(spec["kinds"]):
        if k == "d":
            state[:, i, 4] = (u(SCENES) * 2 - 1) * math.pi
            state[:, i, 5] = (u(SCENES) * 2 - 1) * 0.5
    if spec["targets"]:
        # Targets near the agents (in lidar range), 0.8 m or more from every centre.
        for s in range(SCENES):
            for t in range(spec["targets"]):
                while True:
                    p = state[s, 0, :2] + (u(2) * 2 - 1) * 2.5
                    far = all(float((p - state[s, i, :2]).norm()) > 0.8 for i in range(n))
                    inside = bool((p.abs() < WORLD["semidim"] - TARGET_RADIUS).all())
                    if far and inside:
                        targets[s, t] = p
                        break
    acts = f32(u(STEPS, SCENES, n, 2) * 2 - 1)
    if name == "walls":
        # Pushed outward most of the time: agents press into walls and corners.
        out = torch.sign(state[None, :, :, :2])
        acts = torch.where(u(STEPS, SCENES, n, 2) < 0.8, out * acts.abs(), acts)
    if name in ("contacts", "lidar"):
        # Toward the cluster's centre most of the time: contacts, again and again.
        centre = state[:, :, :2].mean(dim=1, keepdim=True)
        toward = torch.sign(centre - state[:, :, :2])[None]
        acts = torch.where(u(STEPS, SCENES, n, 2) < 0.7, toward * acts.abs(), acts)
    for i, k in enumerate(spec["kinds"]):
        if k == "d":
            # Mostly forward with turns: (v, ω) in [-1, 1].
            acts[:, :, i, 0] = f32(torch.where(u(STEPS, SCENES) < 0.8, acts[:, :, i, 0].abs(), acts[:, :, i, 0]))
    return state, targets, f32(acts)


def build_world(spec):
    world = World(
        batch_dim=SCENES,
        device="cpu",
        dt=WORLD["dt"],
        substeps=WORLD["substeps"],
        drag=WORLD["drag"],
        x_semidim=WORLD["semidim"],
        y_semidim=WORLD["semidim"],
        collision_force=WORLD["collision_force"],
        contact_margin=WORLD["contact_margin"],
    )
    targets = []
    for t in range(spec["targets"]):
        lm = Landmark(name=f"target_{t}", shape=Sphere(TARGET_RADIUS), collide=True)
        world.add_landmark(lm)
        targets.append(lm)
    agents = []
    for i, k in enumerate(spec["kinds"]):
        rng = RANGE_H if k == "h" else RANGE_D
        lidar = Lidar(world, n_rays=N_RAYS, max_range=rng, entity_filter=lambda e: e.name.startswith("target"))
        agent = Agent(
            name=f"agent_{i}",
            shape=Sphere(RADIUS),
            mass=MASS,
            collide=spec["agents_collide"],
            sensors=[lidar] if spec["targets"] else None,
        )
        if k == "d":
            agent.dynamics = DiffDrive(world, integration="rk4")
            agent.dynamics.agent = agent
        world.add_agent(agent)
        agents.append(agent)
    return world, agents, targets


def run(spec, state, targets, acts, perturb=0.0):
    """Runs one case; returns per step (0 = initial) the states [steps+1][scene][agent][6]
    and lidar readings [steps+1][scene][agent][rays]."""
    world, agents, lms = build_world(spec)
    # The perturbation moves each agent its own way (a common shift would leave every
    # contact as it was): agent i by perturb (cos φ_i, sin φ_i), φ_i = 2π i / n + 1.
    n = len(agents)
    for i, a in enumerate(agents):
        phi = 2 * math.pi * i / n + 1.0
        shift = torch.tensor([math.cos(phi), math.sin(phi)]) * perturb
        a.set_pos(state[:, i, :2] + shift, batch_index=None)
        a.set_vel(state[:, i, 2:4].clone(), batch_index=None)
        a.set_rot(state[:, i, 4:5].clone(), batch_index=None)
        a.set_ang_vel(state[:, i, 5:6].clone(), batch_index=None)
    for t, lm in enumerate(lms):
        lm.set_pos(targets[:, t].clone(), batch_index=None)
    # VMAS's AgentState._spawn makes `force` float32 whatever the default dtype, and
    # DiffDrive.process_action writes its force into that tensor in place: a float64 run
    # would still round the diff-drive force to float32 (2e-7 m/s after one step). A
    # float64 tensor of its own keeps the whole run in float64.
    for a in agents:
        a.state.force = torch.zeros(SCENES, 2)
        a.state.torque = torch.zeros(SCENES, 1)

    def record():
        s = torch.stack(
            [torch.cat([a.state.pos, a.state.vel, a.state.rot, a.state.ang_vel], dim=-1) for a in agents], dim=1
        )
        if lms:
            lid = torch.stack([a.sensors[0].measure() for a in agents], dim=1)
        else:
            lid = torch.zeros(SCENES, len(agents), 0)
        return s.clone(), lid.clone()

    states, lidars = [], []
    s, l = record()
    states.append(s)
    lidars.append(l)
    for k in range(STEPS):
        for i, a in enumerate(agents):
            a.action.u = acts[k, :, i].clone()
            a.dynamics.process_action()
        world.step()
        s, l = record()
        states.append(s)
        lidars.append(l)
    return torch.stack(states), torch.stack(lidars)


def arrays_of(name, spec, seed):
    g = torch.Generator().manual_seed(seed)
    state, targets, acts = draw(name, spec, g)
    states, lidars = run(spec, state, targets, acts)
    moved, _ = run(spec, state, targets, acts, perturb=PERTURBATION)
    gap = (moved[..., :4] - states[..., :4]).abs().amax(dim=(-1, -2))  # [steps+1][scene]
    out = [
        ("init_state", "f64", state),
        ("targets", "f64", targets),
        ("actions", "f32", acts),
        ("states", STORE, states),
        ("self_gap", STORE, gap),
    ]
    if spec["targets"]:
        out.append(("lidar", STORE, lidars))
    return out


def header_of(name, spec, arrays):
    return {
        "format": 1,
        "case": name,
        "vmas": vmas.__version__,
        "torch": torch.__version__,
        "dtype": "float64",
        "scenes": SCENES,
        "steps": STEPS,
        "world": WORLD,
        "agents": [{"kind": "holonomic" if k == "h" else "diff_drive", "radius": RADIUS} for k in spec["kinds"]],
        "mass": MASS,
        "agents_collide": spec["agents_collide"],
        "targets": spec["targets"],
        "target_radius": TARGET_RADIUS,
        "lidar": {"n_rays": N_RAYS, "range_holonomic": RANGE_H, "range_diff_drive": RANGE_D},
        "perturbation": PERTURBATION,
        "arrays": [{"name": n, "dtype": d, "shape": list(t.shape)} for n, d, t in arrays],
    }


def encode(header, arrays):
    body = b"".join(
        t.contiguous().to(torch.float32 if d == "f32" else torch.float64).numpy().astype("<" + d[0] + str(int(d[1:]) // 8)).tobytes()
        for _, d, t in arrays
    )
    return (json.dumps(header) + "\n").encode() + body


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="compare with the committed files, write nothing")
    args = ap.parse_args()
    worst = 0.0
    for seed, (name, spec) in enumerate(case_specs().items()):
        arrays = arrays_of(name, spec, 1000 + seed)
        data = encode(header_of(name, spec, arrays), arrays)
        path = HERE / f"{name}.bin"
        gap = arrays[4][2]
        print(f"{name}: VMAS against itself moved by {PERTURBATION:g}: gap {float(gap[1].max()):.2e} after 1 step, "
              f"{float(gap.amax()):.2e} at most (median over scenes at step 100: {float(gap[-1].median()):.2e})")
        if args.check:
            if not path.exists():
                print(f"{name}: {path} missing")
                worst = math.inf
                continue
            old = path.read_bytes()
            same = old == data
            print(f"{name}: {'identical to' if same else 'differs from'} {path.name}")
            worst = max(worst, 0.0 if same else 1.0)
        else:
            path.write_bytes(data)
            print(f"{name}: wrote {path} ({len(data)} bytes)")
    sys.exit(0 if worst == 0.0 else 1)


if __name__ == "__main__":
    main()
