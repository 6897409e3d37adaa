"""The task suites a method is judged on, as scenario text: the same tasks
for every method and on every machine (`shaping-evaluate`, the benchmarks).

* `table4`: the paper's Table 4 (`diagrams/table4.yaml`, 11 tasks);
* `shaping`: the sponge and noodle tasks of `diagrams/shaping.yaml`;
* `heldout`: tasks no scenario file names, drawn with fixed seeds
  (`heldout_task`): object, deformation, plant material the controller
  does not know, depth noise and dropout;
* `goals`: goal shapes, not displacements: held-out draws from their own
  seeds (`GOAL_SEEDS` and up, which no tuning has seen), each target
  taught in simulation first (`shaping.teach`: the arms carry the plant's
  object there and the camera's fused cloud is the goal, one view), then
  shaped to from rest (`target: {taught: ...}`). The teaching runs where
  the task runs (a Ray worker) and is kept in a per-machine cache, so the
  methods of one goal share it;
* a YAML file of named scenario overlays (`{name: {overlay...}}`), each on
  the packaged `shaping.yaml` defaults.

A `Task` is plain data (a name and scenario text), so a task can run in
any process or on any machine that has the package."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import yaml

from shaping.scenarios import scenario_path

HELDOUT_OBJECTS = ("sponge", "thin_convoluted_foam", "foam_noodle")
HELDOUT_KINDS = ("bending", "torsion", "compression", "stretching", "mix")
SUITES = ("table4", "shaping", "heldout", "goals")
GOAL_SEEDS = 2000  # the goals' held-out seeds (benchmarks/goals.py draws the same)
MAX_DRAWS = 20  # a held-out task whose target the arms cannot reach is drawn again, at most this often


@dataclasses.dataclass(frozen=True)
class Task:
    """One task: `scenario_file`/`scenario_name` (None for a held-out
    draw) and the overlay `scenario_text` on it."""

    suite: str
    name: str
    object: str
    scenario_text: str
    scenario_file: str | None = None
    scenario_name: str | None = None
    heldout_index: int | None = None  # a held-out task: redrawn (attempt 1, 2, ...) while unreachable
    goal_index: int | None = None  # a goal task: its target taught first (`taught_goal`)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def overlay_onto(text: str, overlay: str) -> str:
    """Two YAML flow mappings merged (the overlay's keys win; one level of
    mappings merged key by key)."""
    a, b = yaml.safe_load(text) or {}, yaml.safe_load(overlay) or {}
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(a.get(k), dict):
            a[k] = {**a[k], **v}
        else:
            a[k] = v
    return yaml.safe_dump(a, default_flow_style=True, width=10_000).strip()


def _heldout_target(kind: str, obj: str, rng: np.random.Generator) -> dict:
    """Gripper displacements (left, right) for one deformation kind."""
    s = rng.choice([-1.0, 1.0])
    t_l, r_l, t_r, r_r = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
    rod = obj == "foam_noodle"
    if kind == "bending":
        ang = s * rng.uniform(8, 20)
        axis = 2 if rod or rng.random() < 0.5 else 0  # in plane (about z) or out of plane (about x)
        r_l[axis], r_r[axis] = ang, -ang
        shorten = rng.uniform(0.002, 0.01)
        t_l[1], t_r[1] = -shorten, shorten
        if rod:  # a rod bends out of plane too: ends up and down
            dz = rng.uniform(0.0, 0.04) * s
            t_l[2], t_r[2] = dz, -dz
    elif kind == "torsion":
        ang = s * rng.uniform(8, 20)
        r_l[1], r_r[1] = ang, -ang
    elif kind == "compression":
        c = rng.uniform(0.005, 0.02) if not rod else rng.uniform(0.003, 0.01)
        t_l[1], t_r[1] = -c, c
        tilt = s * rng.uniform(0, 15)  # with a tilt, as the paper's compression-with-rotation
        r_l[0], r_r[0] = tilt, -tilt
        if rod:  # a pure push buckles a rod: bend it as it is pushed
            r_l[2], r_r[2] = 10.0 * s, 10.0 * s
    elif kind == "stretching":
        c = rng.uniform(0.003, 0.01)
        t_l[1], t_r[1] = c, -c
    else:  # a mix of all, smaller each
        ang = rng.uniform(-12, 12, 3)
        r_l, r_r = ang.copy(), -ang.copy()
        if rod:
            r_l[1], r_r[1] = 0.0, 0.0
        t = rng.uniform(-0.01, 0.01, 3)
        t_l, t_r = t.copy(), -t.copy()
        t_l[1] = -abs(t_l[1]) if rng.random() < 0.5 else abs(t_l[1]) * 0.5
        t_r[1] = -t_l[1]
    fmt = lambda v: "[" + ", ".join(f"{x:.4f}" for x in v) + "]"  # noqa: E731
    return {"left": {"translation": fmt(t_l), "rpy_deg": fmt(r_l)},
            "right": {"translation": fmt(t_r), "rpy_deg": fmt(r_r)}}


def heldout_task(i: int, attempt: int = 0) -> tuple[str, dict]:
    """The held-out task `i` (its `attempt`-th draw): scenario text and
    what was drawn. Seeded by (2026, i, attempt): the same on every
    machine. The object cycles through HELDOUT_OBJECTS, the deformation
    through HELDOUT_KINDS; E in [3e4, 3e5] Pa (log-uniform), nu in [0.2,
    0.45], density in [10, 60] kg/m^3, while the controller's model keeps
    its defaults; every plant mesh at 400 vertices (at 135, linear tets lock
    at the high end of nu)."""
    rng = np.random.default_rng([2026, i, attempt])
    obj = HELDOUT_OBJECTS[i % len(HELDOUT_OBJECTS)]
    kind = HELDOUT_KINDS[(i // len(HELDOUT_OBJECTS)) % len(HELDOUT_KINDS)]
    E = float(np.exp(rng.uniform(np.log(3e4), np.log(3e5))))
    nu = float(rng.uniform(0.2, 0.45))
    rho = float(rng.uniform(10, 60))
    tg = _heldout_target(kind, obj, rng)
    text = (f"{{object: {{kind: {obj}}}, plant_mesh: {{target_nodes: 400}}, "
            f"plant_material: {{youngs_modulus: {E:.6g}, poissons_ratio: {nu:.4f}, mass_density: {rho:.3f}, "
            f"mass_damping: 5.0, stiffness_damping: 0.01}}, "
            f"camera: {{depth_noise_std_at_1m: 0.0026, depth_dropout: 0.02}}, random_seed: {i}, "
            f"target: {{left: {{translation: {tg['left']['translation']}, rpy_deg: {tg['left']['rpy_deg']}}}, "
            f"right: {{translation: {tg['right']['translation']}, rpy_deg: {tg['right']['rpy_deg']}}}}}}}")
    return text, {"object": obj, "kind": kind, "E": E, "nu": nu, "rho": rho, "target": tg}


def _file_tasks(suite: str, file_name: str, kinds: tuple[str, ...] | None) -> list[Task]:
    path = scenario_path(file_name)
    doc = yaml.safe_load(path.read_text())
    out = []
    for name, v in doc.items():
        if not (isinstance(v, dict) and v.get("target")):
            continue
        kind = (v.get("object") or {}).get("kind", "sponge")
        if kinds is None or kind in kinds:
            out.append(Task(suite, name, kind, "{}", str(path), name))
    return out


def suite_tasks(suite: str, count: int | None = None, first: int = 0) -> list[Task]:
    """The tasks of a suite (module doc). `count`: the held-out set's size
    per object kind (default 10: 30 tasks); for the others, at most this
    many of the suite's tasks. A path names a file of overlays."""
    if suite == "table4":
        tasks = _file_tasks(suite, "table4.yaml", None)
    elif suite == "shaping":
        tasks = _file_tasks(suite, "shaping.yaml", ("sponge", "foam_noodle"))
    elif suite == "heldout":
        n = len(HELDOUT_OBJECTS) * (10 if count is None else count)
        return [Task(suite, f"heldout_{i}", HELDOUT_OBJECTS[i % len(HELDOUT_OBJECTS)], heldout_task(i)[0],
                     heldout_index=i) for i in range(first, first + n)]
    elif suite == "goals":  # as many per object kind as the held-out set (default 10: 30 goals)
        n = len(HELDOUT_OBJECTS) * (10 if count is None else count)
        return [Task(suite, f"goal_{i}", HELDOUT_OBJECTS[(GOAL_SEEDS + i) % len(HELDOUT_OBJECTS)],
                     without_target(heldout_task(GOAL_SEEDS + i)[0]), goal_index=i)
                for i in range(first, first + n)]
    else:
        path = Path(suite)
        if not path.is_file():
            raise ValueError(f"unknown suite {suite!r}: one of {', '.join(SUITES)}, or a YAML file of named "
                             "scenario overlays")
        try:
            doc = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: not YAML: {e}") from None
        if not isinstance(doc, dict) or not all(isinstance(v, dict) for v in doc.values()):
            raise ValueError(f"{path}: a suite file maps task names to scenario overlays ({{name: {{...}}}})")
        default = scenario_path("shaping.yaml")
        tasks = [Task(path.stem, str(name), (v.get("object") or {}).get("kind", "sponge"),
                      yaml.safe_dump(v, default_flow_style=True, width=10_000).strip(), str(default),
                      "sponge_bend_z") for name, v in doc.items()]
    tasks = tasks[first:]
    return tasks if count is None else tasks[:count]


def load_task(task: Task, overlay: str = "{}"):
    """The scenario of a task with a method's overlay on it, and its built
    shaping diagram when it had to be built to check the target (a held-out
    draw the arms cannot reach is drawn again; the loop refuses those before
    moving, so they are not tasks), else None. Returns (scenario, setup,
    scenario_text)."""
    from shaping.cell.loading import load_scenario
    from shaping.closed_loop import build_shaping_diagram

    if task.goal_index is not None:
        base, goal_yaml = taught_goal(task.goal_index)
        text = overlay_onto(base[:-1] + ", target: {taught: %s}}" % goal_yaml, overlay)
        return load_scenario(scenario_text=text), None, text
    if task.heldout_index is None:
        text = overlay_onto(task.scenario_text, overlay)
        return load_scenario(task.scenario_file, task.scenario_name, text), None, text
    for attempt in range(MAX_DRAWS):
        text = overlay_onto(heldout_task(task.heldout_index, attempt)[0], overlay)
        sc = load_scenario(scenario_text=text)
        setup = build_shaping_diagram(sc)
        if not setup.target_check:
            return sc, setup, text
    raise RuntimeError(f"held-out task {task.heldout_index}: no reachable target in {MAX_DRAWS} draws")


def without_target(text: str) -> str:
    """A held-out task's scenario text without its target (the last key)."""
    return text[:text.index(", target:")] + "}"


def target_keyframes(target: dict) -> str:
    """The held-out target's displacements as one scripted keyframe (at 2 s)."""
    l, r = target["left"], target["right"]
    return (f"scripted_motion: {{keyframes: [{{time: 2.0, left: {{translation: {l['translation']}, "
            f"rpy_deg: {l['rpy_deg']}}}, right: {{translation: {r['translation']}, rpy_deg: {r['rpy_deg']}}}}}]}}")


def goal_cache() -> Path:
    """Where taught goals are kept on this machine: $SHAPING_GOAL_CACHE, else
    a folder in the system's temporary directory."""
    import os
    import tempfile

    return Path(os.environ.get("SHAPING_GOAL_CACHE") or Path(tempfile.gettempdir()) / "shaping_goals")


def taught_goal(i: int) -> tuple[str, str]:
    """Goal task i: (its scenario text without a target, the taught goal's
    YAML). The held-out draw GOAL_SEEDS + i (the next attempt where the arms
    cannot make its displacements) is taught in simulation once per machine:
    a goal is the same on every machine (the simulation is deterministic),
    and each is taught into a private folder and renamed into the cache, so
    two workers teaching it at once both end with one whole goal."""
    import hashlib
    import shutil
    import tempfile

    from shaping.cell.loading import load_scenario
    from shaping.teach import teach

    cache = goal_cache()
    cache.mkdir(parents=True, exist_ok=True)
    last = None
    for attempt in range(MAX_DRAWS):
        text, meta = heldout_task(GOAL_SEEDS + i, attempt)
        base = without_target(text)
        teach_text = base[:-1] + ", " + target_keyframes(meta["target"]) + "}"
        key = hashlib.sha256(teach_text.encode()).hexdigest()[:16]
        done = cache / f"goal_{i}_{key}"
        if (done / "goal.yaml").is_file():
            return base, str(done / "goal.yaml")
        if (cache / f"goal_{i}_{key}.unteachable").is_file():
            continue
        work = Path(tempfile.mkdtemp(prefix=f"goal_{i}_", dir=cache))
        try:
            teach(load_scenario(scenario_text=teach_text), work / "goal.ply")
        except (ValueError, RuntimeError) as e:  # the arms cannot make these displacements: the next draw
            shutil.rmtree(work, ignore_errors=True)
            (cache / f"goal_{i}_{key}.unteachable").write_text(str(e))
            last = e
            continue
        try:
            work.rename(done)
        except OSError:  # another worker taught it first: theirs is as good
            shutil.rmtree(work, ignore_errors=True)
        return base, str(done / "goal.yaml")
    raise RuntimeError(f"goal task {i}: nothing teachable in {MAX_DRAWS} draws ({last})")
