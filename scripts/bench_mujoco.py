#!/usr/bin/env python3
"""MuJoCo's cost of one physics step of the PhantomX, beside `sim-server bench` (rapier).

Run it through `scripts/bench-mujoco`, which keeps MuJoCo in a scratch venv under target/: MuJoCo
is not a dependency of the project, only the yardstick of this comparison.

What it measures: the wall-clock time of `mujoco.mj_step` on robot/model/phantomx.urdf in the two
scenarios of sim-server/src/bench.rs, N steps x R repetitions each (defaults 5000 x 7, as there):
median / min / max over the repetitions of the mean µs per step, and the torso height at the end
of the last repetition (standing must stay up: about 0.11 m).
  standing-pd    from the standing pose, every joint held at the standing angles by the servo's
                 PD loop at the physics rate, inside MuJoCo (no Python per step);
  random-torque  from the standing pose, uniform random torque commands in ±1.5 N·m, new ones
                 every 20 physics steps (50 Hz control), seeded (numpy's PCG64, not rapier's
                 ChaCha8: the same distribution, not the same numbers).
Each scenario is timed two ways. The headline, `nstep`, is one `mj_step(model, data, nstep=20)`
call per control period: MuJoCo's own cost, the binding's per-call overhead spread over 20 steps.
`per-call` is one `mj_step` call per physics step, as a naive Python loop steps; the difference
is Python's overhead per call. Random torques are drawn before the timed loop; every repetition
starts from the placed standing pose at rest (untimed), as rapier's `reset`. An untimed extra
repetition reads the mean solver iterations and contacts per step.

The model, built from the same URDF with MjSpec (MuJoCo compiles URDF; this one's collision
shapes are all primitives, boxes and capsules, no meshes, and it has no visual elements):
  - dt 1 ms, gravity 9.81, friction 1.0 (sliding only, condim 3), a ground plane; the torso
    (base_link) gets a free joint; the 18 hinges keep the URDF's axes and limits (and its effort,
    1.5 N·m, as MuJoCo's per-joint actuator force limit); masses and inertias are the URDF's.
  - Each joint: armature 2e-4 kg·m², damping 0.02 N·m·s/rad (the gearbox, always on).
  - The servo is MuJoCo's `dcmotor` actuator (nominal 12 V, stall 1.5 N·m, no-load 6.2 rad/s)
    behind its current-controlled driver, with drive voltage capped at 12 V and torque at ±1.5
    N·m: the commanded torque is delivered exactly until the motor's line stall·(1 − ω/6.2)
    caps it while driving (beyond 6.2 rad/s the line brakes); braking gets the full stall
    torque. That is rapier's AX-12A model (sim-server/src/actuator.rs), checked point by point.
    standing-pd commands angles (the controller's kp 6, kd 0.15: kp·(q* − q) − kd·q̇),
    random-torque commands torques (`ff` input, ctrlrange ±1.5).
  - Contacts: only the torso box and the six tibia capsules (the feet) touch the ground, and no
    robot shape touches another (contype 1 / conaffinity 0 on them, 0 / 1 on the ground), as
    rapier's `Contact::TorsoAndFeet` with its collision groups. The coxa and femur boxes are
    left out of the model, as rapier gives them no collider. `--all-link-contacts` keeps them,
    touching the ground only, as rapier's flag of that name.
  - Placement: the standing angles (coxa 0, femur 0.3, tibia -0.2 rad on every leg), at rest,
    the lowest shape 1 mm above the ground (the feet; torso at 0.1129 m), as rapier's reset.
How it differs from rapier's simulation (sim-server/src/sim.rs, shared/src/config.rs):
  - Coordinates and solver: MuJoCo's joints are exact (generalised coordinates, 24 dof, no joint
    constraints), and its contacts and limits go to its default Newton solver (<= 100 iterations,
    tolerance 1e-8, line search <= 50) with a pyramidal friction cone; rapier's joints are
    impulse constraints between 19 free bodies, solved with the contacts by 2 substeps x 3
    projected Gauss-Seidel passes. Limits: MuJoCo adds a limit row only while a joint is past
    its limit (margin 0); rapier while it is within 0.05 rad plus two steps' travel of it.
  - Integrator: `implicitfast` by default, MuJoCo's recommended one for robots: the velocity
    terms, joint damping, the PD's kd and the motor's line, are implicit (checked on one tibia:
    kd 2 stable where Euler diverges; no overshoot of the no-load speed), kp explicit. rapier:
    symplectic Euler with kp, kd and the gearbox damping explicit at the last step's speed and
    the motor's line implicit (a velocity motor in the solver). `--integrator euler` is MuJoCo's
    default (only joint damping implicit).
  - Rotor inertia: MuJoCo's `armature` is on the joint coordinate; rapier adds armature·aaᵀ to
    the child link's inertia, which also resists the parent's rotation about the axis
    (docs/simulator.md, Physics fidelity).
  - Contact softness: rapier's ground is a 200 Hz, damping-ratio 10 spring (a standing foot rests
    0.08 mm deep); here the ground's solref is (0.002 s, 1), the stiffest time constant MuJoCo
    takes at dt 1 ms (2·dt), with the default solimp (0.9, 0.95, 0.001): a standing foot rests
    about 0.45 mm deep (reported at the end of standing-pd).
  - The ground is a MuJoCo plane, rapier's a half-space: the same flat ground. MuJoCo computes in
    double precision, rapier in f32. Python's time is outside `nstep`'s figure; rapier's bench
    is all Rust.
"""

import argparse
import gc
import json
import math
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_URDF = ROOT / "robot" / "model" / "phantomx.urdf"

# SimConfig / ServoConfig defaults, shared/src/config.rs.
DT = 1e-3  # s
GRAVITY = 9.81  # m/s²
FRICTION = 1.0
STALL_TORQUE = 1.5  # N·m
NO_LOAD_SPEED = 6.2  # rad/s
SUPPLY = 12.0  # V, the AX-12A's; with stall and no-load speed it fixes the DC motor's K and R
ARMATURE = 2e-4  # kg·m²
GEARBOX_DAMPING = 0.02  # N·m·s/rad
KP = 6.0  # N·m/rad
KD = 0.15  # N·m·s/rad
CONTROL_PERIOD = 20  # physics steps per control period (50 Hz at 1 ms)
DROP_CLEARANCE = 1e-3  # m, lowest point above the ground at reset (sim.rs)
# MuJoCo's stiffest contact time constant without disabling its safety clamp: 2·dt.
CONTACT_SOLREF = (2 * DT, 1.0)

LEGS = ["L1", "L2", "L3", "R1", "R2", "R3"]
KINDS = ["coxa", "femur", "tibia"]
JOINTS = [f"{leg}_{kind}" for leg in LEGS for kind in KINDS]  # shared::topology order
# robot/src/pose.rs, InitialPose::Standing: coxa, femur, tibia of every leg.
STANDING_LEG = [0.0, 0.3, -0.2]
STANDING = [STANDING_LEG[i % 3] for i in range(len(JOINTS))]
TORSO = "base_link"
FEET = [f"{leg}_tibia_link" for leg in LEGS]

SCENARIOS = ["standing-pd", "random-torque"]
INTEGRATORS = ["implicitfast", "euler", "implicit", "rk4"]
SOLVERS = ["newton", "cg", "pgs"]


def parse_args(argv):
    p = argparse.ArgumentParser(
        prog="scripts/bench-mujoco",
        description=(
            "MuJoCo's physics step on the PhantomX URDF, in the scenarios of `sim-server bench` "
            "(standing-pd, random-torque), for a side-by-side comparison with rapier. "
            "The wrapper installs MuJoCo into target/venv-mujoco on first use. "
            "The model and how it differs from rapier's: the docstring of scripts/bench_mujoco.py."
        ),
    )
    p.add_argument("--steps", type=int, default=5000, help="physics steps per repetition (default 5000)")
    p.add_argument("--repetitions", type=int, default=7, help="repetitions per scenario; the median is reported (default 7)")
    p.add_argument("--seed", type=int, default=1, help="seed of the random torques (default 1)")
    p.add_argument("--json", metavar="FILE", help="also write the report as JSON to FILE ('-': print JSON instead of the table)")
    p.add_argument("--urdf", type=Path, default=DEFAULT_URDF, help="robot model (default robot/model/phantomx.urdf)")
    p.add_argument("--integrator", choices=INTEGRATORS, default="implicitfast", help="MuJoCo integrator (default implicitfast)")
    p.add_argument("--solver", choices=SOLVERS, default="newton", help="MuJoCo constraint solver (default newton, MuJoCo's default)")
    p.add_argument("--all-link-contacts", action="store_true", help="let every link's shape touch the ground, not only torso and feet")
    p.add_argument("--save-xml", metavar="FILE", help="write the MJCF of the standing-pd model to FILE")
    a = p.parse_args(argv)
    if a.steps <= 0 or a.repetitions <= 0:
        p.error("--steps and --repetitions must be positive")
    if not a.urdf.is_file():
        p.error(f"no URDF at {a.urdf}")
    return a


def build_spec(mujoco, args, scenario):
    """The MjSpec of the robot on a ground plane, with the actuators of `scenario`."""
    spec = mujoco.MjSpec.from_file(str(args.urdf))
    opt = spec.option
    opt.timestep = DT
    opt.gravity = [0.0, 0.0, -GRAVITY]
    opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{args.integrator.upper()}")
    opt.solver = getattr(mujoco.mjtSolver, f"mjSOL_{args.solver.upper()}")

    torso = spec.body(TORSO)
    if torso is None:
        sys.exit(f"bench-mujoco: {args.urdf} has no link `{TORSO}`")
    torso.add_freejoint(name="torso")

    # Contacts: ground (contype 0, conaffinity 1) against robot shapes (contype 1,
    # conaffinity 0): robot-ground pairs collide, robot-robot pairs never do.
    # Shapes that touch nothing are left out, as rapier gives them no collider (MuJoCo's URDF
    # import would discard them anyway: compiler `discardvisual`).
    touching = {TORSO, *FEET}
    for body in spec.bodies:
        if body.name == "world":
            continue
        for geom in list(body.geoms):
            if args.all_link_contacts or body.name in touching:
                geom.contype, geom.conaffinity = 1, 0
                geom.condim = 3
                geom.friction = [FRICTION, 0.005, 0.0001]
            else:
                spec.delete(geom)
    spec.worldbody.add_geom(
        name="ground",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0.0, 0.0, 1.0],
        contype=0,
        conaffinity=1,
        condim=3,
        friction=[FRICTION, 0.005, 0.0001],
        solref=list(CONTACT_SOLREF),
    )

    for name in JOINTS:
        joint = spec.joint(name)
        if joint is None:
            sys.exit(f"bench-mujoco: {args.urdf} has no joint `{name}`")
        joint.armature = ARMATURE
        joint.damping = [GEARBOX_DAMPING, 0.0, 0.0]  # linear only
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        # The AX-12A as MuJoCo's DC motor with a current-controlled driver: the commanded torque
        # (PD of the target angle, or the torque itself) is delivered exactly while the drive
        # voltage stays within SUPPLY; beyond, the motor gives its line stall·(1 − ω/ω₀);
        # `saturation` caps it at ±stall (so braking gets the full stall torque).
        if scenario == "standing-pd":
            inputs = mujoco.mjtCtrlInput.mjINPUT_POS
            controller = [KP, 0.0, KD, 0.0, 0.0, SUPPLY]  # kp ki kd slewmax Imax Vmax
        else:
            inputs = mujoco.mjtCtrlInput.mjINPUT_FF
            controller = [0.0, 0.0, 0.0, 0.0, 0.0, SUPPLY]
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = [-STALL_TORQUE, STALL_TORQUE]
        error = act.set_to_dcmotor(
            motorconst=[0.0, 0.0],
            resistance=0.0,
            nominal=[SUPPLY, STALL_TORQUE, NO_LOAD_SPEED],
            saturation=[STALL_TORQUE, 0.0, 0.0],
            controller=controller,
            ctrlspec=int(inputs),
        )
        if error:
            sys.exit(f"bench-mujoco: dcmotor actuator of {name}: {error}")
    return spec


def lowest_point(mujoco, m, d, g):
    """Lowest Z of geom g, as rapier's `lowest_point` (capsules and cylinders alike)."""
    r = d.geom_xmat[g].reshape(3, 3)
    centre = d.geom_xpos[g][2]
    size = m.geom_size[g]
    t = int(m.geom_type[g])
    geom = mujoco.mjtGeom
    if t == int(geom.mjGEOM_BOX):
        return centre - sum(abs(r[2, i]) * size[i] for i in range(3))
    if t == int(geom.mjGEOM_SPHERE):
        return centre - size[0]
    if t in (int(geom.mjGEOM_CAPSULE), int(geom.mjGEOM_CYLINDER)):
        return centre - abs(r[2, 2]) * size[1] - size[0]
    raise SystemExit(f"bench-mujoco: geom {g} has a shape rapier's model does not take ({t})")


class Robot:
    """A compiled model with the indices the benchmark reads."""

    def __init__(self, mujoco, spec):
        self.mj = mujoco
        self.m = spec.compile()
        self.d = mujoco.MjData(self.m)
        m = self.m
        self.qadr = [m.joint(n).qposadr[0] for n in JOINTS]
        self.act = [m.actuator(n).id for n in JOINTS]
        assert self.act == list(range(len(JOINTS))), "actuators out of joint order"
        self.torso = m.body(TORSO).id
        self.free = m.joint("torso").qposadr[0]
        self.robot_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]
        self.foot_geoms = [g for g in self.robot_geoms if m.body(m.geom_bodyid[g]).name in FEET]

    def place_standing(self, scenario):
        """Standing angles, at rest, the lowest shape DROP_CLEARANCE above the ground."""
        mj, m, d = self.mj, self.m, self.d
        mj.mj_resetData(m, d)
        f = self.free
        d.qpos[f : f + 7] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]  # position, unit quaternion
        for adr, q in zip(self.qadr, STANDING):
            d.qpos[adr] = q
        mj.mj_kinematics(m, d)
        lowest = min(lowest_point(mj, m, d, g) for g in self.robot_geoms)
        d.qpos[f + 2] = DROP_CLEARANCE - lowest
        d.ctrl[:] = STANDING if scenario == "standing-pd" else 0.0
        mj.mj_forward(m, d)

    def torso_height(self):
        return float(self.d.xpos[self.torso][2])

    def foot_penetration_mm(self):
        deepest = min(lowest_point(self.mj, self.m, self.d, g) for g in self.foot_geoms)
        return max(0.0, -deepest) * 1e3

    def blew_up(self):
        d = self.d
        bad = [i for i in range(self.m.nq) if not math.isfinite(d.qpos[i])]
        warnings = {
            str(mj_w).split(".")[-1]: int(d.warning[int(mj_w)].number)
            for mj_w in self.mj.mjtWarning.__members__.values()
            if int(mj_w) < len(d.warning) and d.warning[int(mj_w)].number > 0
        }
        return bad, warnings


def torque_draws(np, rng, steps):
    """Random torques of one repetition: one row of 18 per control period."""
    periods = -(-steps // CONTROL_PERIOD)
    return rng.uniform(-STALL_TORQUE, STALL_TORQUE, size=(periods, len(JOINTS)))


def time_nstep(mj, m, d, steps, ctrls):
    """µs per step, one mj_step(nstep=20) call per control period."""
    step = mj.mj_step
    full, rest = divmod(steps, CONTROL_PERIOD)
    t0 = time.perf_counter_ns()
    if ctrls is None:
        for _ in range(full):
            step(m, d, CONTROL_PERIOD)
        if rest:
            step(m, d, rest)
    else:
        ctrl = d.ctrl
        for k in range(full):
            ctrl[:] = ctrls[k]
            step(m, d, CONTROL_PERIOD)
        if rest:
            ctrl[:] = ctrls[full]
            step(m, d, rest)
    return (time.perf_counter_ns() - t0) / 1e3 / steps


def time_per_call(mj, m, d, steps, ctrls):
    """µs per step, one mj_step call per physics step."""
    step = mj.mj_step
    t0 = time.perf_counter_ns()
    if ctrls is None:
        for _ in range(steps):
            step(m, d)
    else:
        ctrl = d.ctrl
        for k in range(steps):
            if k % CONTROL_PERIOD == 0:
                ctrl[:] = ctrls[k // CONTROL_PERIOD]
            step(m, d)
    return (time.perf_counter_ns() - t0) / 1e3 / steps


def run_scenario(mj, np, args, scenario, loop, robot):
    m, d = robot.m, robot.d
    timer = time_nstep if loop == "nstep" else time_per_call
    rng = np.random.default_rng(args.seed)
    times = []
    for _ in range(args.repetitions):
        robot.place_standing(scenario)
        ctrls = torque_draws(np, rng, args.steps) if scenario == "random-torque" else None
        gc.disable()
        try:
            times.append(timer(mj, m, d, args.steps, ctrls))
        finally:
            gc.enable()
    times.sort()
    median = statistics.median(times)
    bad, warnings = robot.blew_up()
    result = {
        "scenario": scenario,
        "loop": loop,
        "us_per_step_median": median,
        "us_per_step_min": times[0],
        "us_per_step_max": times[-1],
        "steps_per_second": 1e6 / median,
        "final_torso_height": robot.torso_height(),
        "final_foot_penetration_mm": robot.foot_penetration_mm(),
        "final_contacts": int(d.ncon),
    }
    if bad:
        result["non_finite_qpos"] = bad
    if warnings:
        result["mujoco_warnings"] = warnings
    return result


def diagnose(mj, np, args, scenario, robot):
    """One untimed repetition read out after every step: mean solver iterations and contacts."""
    m, d = robot.m, robot.d
    robot.place_standing(scenario)
    ctrls = (
        torque_draws(np, np.random.default_rng(args.seed), args.steps)
        if scenario == "random-torque"
        else None
    )
    iters = contacts = 0
    deepest = 0.0
    for k in range(args.steps):
        if ctrls is not None and k % CONTROL_PERIOD == 0:
            d.ctrl[:] = ctrls[k // CONTROL_PERIOD]
        mj.mj_step(m, d)
        iters += int(d.solver_niter[0])
        contacts += d.ncon
        if d.ncon:
            deepest = max(deepest, -float(d.contact.dist[: d.ncon].min()))
    return {
        "mean_solver_iterations": iters / args.steps,
        "mean_contacts": contacts / args.steps,
        "deepest_contact_mm": deepest * 1e3,
    }


def table(report):
    cfg = report
    out = [
        f"MuJoCo {cfg['mujoco_version']}, dt {cfg['dt'] * 1e3:g} ms, integrator {cfg['integrator']}, "
        f"solver {cfg['solver']} (<= {cfg['solver_iterations']} iterations, tolerance {cfg['tolerance']:g}), "
        f"{cfg['cone']} cone, contacts {cfg['contact']}, {cfg['steps_per_repetition']} steps x "
        f"{cfg['repetitions']} repetitions, control period {cfg['control_period_steps']} steps",
        "scenario        loop       µs/step (median)   min      max      steps/s   final torso z (m)",
    ]
    for r in cfg["results"]:
        line = (
            f"{r['scenario']:<15} {r['loop']:<9} {r['us_per_step_median']:>10.2f}       "
            f"{r['us_per_step_min']:>7.2f}  {r['us_per_step_max']:>7.2f}  {r['steps_per_second']:>8.0f}   "
            f"{r['final_torso_height']:.3f}"
        )
        if "non_finite_qpos" in r or "mujoco_warnings" in r:
            line += f"   BLOW-UP/WARNINGS {r.get('non_finite_qpos', '')} {r.get('mujoco_warnings', '')}"
        out.append(line)
    out.append("nstep: one mj_step(nstep=20) call per control period (MuJoCo's own cost); "
               "per-call: one mj_step call per physics step (with Python's call overhead)")
    for name, dg in cfg["diagnostics"].items():
        final = next(r for r in cfg["results"] if r["scenario"] == name)
        out.append(
            f"{name}: per step {dg['mean_solver_iterations']:.2f} solver iterations, "
            f"{dg['mean_contacts']:.2f} contacts; deepest contact {dg['deepest_contact_mm']:.2f} mm, "
            f"deepest foot at the end {final['final_foot_penetration_mm']:.3f} mm"
        )
    return "\n".join(out) + "\n"


def main(argv):
    args = parse_args(argv)
    import mujoco
    import numpy as np

    robots = {}
    for scenario in SCENARIOS:
        robots[scenario] = Robot(mujoco, build_spec(mujoco, args, scenario))
    if args.save_xml:
        spec = build_spec(mujoco, args, "standing-pd")
        spec.compile()
        Path(args.save_xml).write_text(spec.to_xml())

    results = []
    for scenario in SCENARIOS:
        for loop in ("nstep", "per-call"):
            results.append(run_scenario(mujoco, np, args, scenario, loop, robots[scenario]))
    diagnostics = {s: diagnose(mujoco, np, args, s, robots[s]) for s in SCENARIOS}

    opt = robots["standing-pd"].m.opt
    report = {
        "engine": "mujoco",
        "mujoco_version": mujoco.__version__,
        "urdf": str(args.urdf),
        "dt": float(opt.timestep),
        "integrator": args.integrator,
        "solver": args.solver,
        "solver_iterations": int(opt.iterations),
        "ls_iterations": int(opt.ls_iterations),
        "tolerance": float(opt.tolerance),
        "cone": "pyramidal" if opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL else "elliptic",
        "contact": "all-links" if args.all_link_contacts else "torso-and-feet",
        "contact_solref": list(CONTACT_SOLREF),
        "control_period_steps": CONTROL_PERIOD,
        "steps_per_repetition": args.steps,
        "repetitions": args.repetitions,
        "seed": args.seed,
        "nq": int(robots["standing-pd"].m.nq),
        "nv": int(robots["standing-pd"].m.nv),
        "results": results,
        "diagnostics": diagnostics,
    }
    if args.json == "-":
        print(json.dumps(report))
        return 0
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    sys.stdout.write(table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
