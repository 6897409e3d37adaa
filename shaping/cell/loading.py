"""Reading scenarios: YAML files and overlays, through Drake's own
`yaml_load_typed`, with errors that name the file, the line or the key.

A scenario file holds named scenarios at its top level::

    sponge_bend:
      object: {kind: sponge}
      scripted_motion: {...}

``load_scenario(file, name, overlay_text)`` reads one of them, applies a
YAML overlay (``--scenario_text``) and checks every value
(`Scenario.check`). Drake judges the keys and types; when it refuses
something, the error names the innermost key it refused and, for an
unknown key, the keys that would be valid there. The types themselves and
their range checks are in `shaping.cell.config`.
"""

import dataclasses
import typing
from pathlib import Path
from typing import Dict, List

import yaml
from pydrake.common.yaml import yaml_load_typed

from shaping.cell.config import Scenario, ScenarioError


class _Tagged:
    """A YAML node with a tag (`!Rpy {deg: [...]}`): Drake's typed loader
    picks a variant by it; PyYAML's safe loader would refuse it."""

    def __init__(self, tag: str, value):
        self.tag, self.value = tag, value


MAX_YAML_DEPTH = 32  # a scenario nests about 6 deep; far deeper is a mistake (PyYAML recurses)


class _TagLoader(yaml.SafeLoader):
    def construct_mapping(self, node, deep=False):
        """A mapping whose keys are unique: a key given twice is refused
        with its line (YAML's loaders keep the last one silently)."""
        if isinstance(node, yaml.MappingNode):
            first = {}
            for key_node, _ in node.value:
                if isinstance(key_node, yaml.ScalarNode):
                    key = key_node.value
                    if key in first:
                        raise yaml.constructor.ConstructorError(
                            None, None, f"the key '{key}' is given twice (first on line {first[key] + 1})",
                            key_node.start_mark)
                    first[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep)


class _TagDumper(yaml.SafeDumper):
    pass


def _construct_tagged(loader, tag_suffix, node):
    if isinstance(node, yaml.MappingNode):
        value = loader.construct_mapping(node, deep=True)
    elif isinstance(node, yaml.SequenceNode):
        value = loader.construct_sequence(node, deep=True)
    else:
        value = loader.construct_scalar(node)
    return _Tagged("!" + tag_suffix, value)


def _represent_tagged(dumper, t: _Tagged):
    if isinstance(t.value, dict):
        return dumper.represent_mapping(t.tag, t.value)
    if isinstance(t.value, list):
        return dumper.represent_sequence(t.tag, t.value)
    return dumper.represent_scalar(t.tag, t.value)


_TagLoader.add_multi_constructor("!", _construct_tagged)
_TagDumper.add_representer(_Tagged, _represent_tagged)


def _fields_of(schema) -> dict | None:
    """name -> type of a dataclass or of a Drake config type (a pydrake
    class with `__fields__`), else None."""
    if dataclasses.is_dataclass(schema):
        hints = typing.get_type_hints(schema)
        return {f.name: hints[f.name] for f in dataclasses.fields(schema)}
    fields = getattr(schema, "__fields__", None)
    if isinstance(fields, tuple) and all(hasattr(f, "name") for f in fields):
        return {f.name: f.type for f in fields}
    return None


def _schema_of(tp):
    """What to check a value against: a dataclass or Drake config type,
    ("list", inner), ("dict", inner), ("variant", alternatives), or None."""
    origin = typing.get_origin(tp)
    if origin in (list, List):
        return ("list", _schema_of(typing.get_args(tp)[0]))
    if origin in (dict, Dict):
        return ("dict", _schema_of(typing.get_args(tp)[1]))
    if origin is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _schema_of(args[0])
        return ("variant", args)
    if _fields_of(tp) is not None:
        return tp
    return None


def _drake_load(raw: dict, defaults: "Scenario", where: str) -> "Scenario":
    """Drake's `yaml_load_typed` on a scenario mapping over `defaults`. Drake
    judges every key and type; when it refuses, `_locate` asks it again
    about each part, so the error names the innermost key it refused, with
    Drake's reason (and, for an unknown key, the keys that are valid there)."""
    try:
        return yaml_load_typed(schema=Scenario, data=_dump(raw), defaults=defaults)
    except _DRAKE_ERRORS as e:
        def refused(part):
            try:
                yaml_load_typed(schema=Scenario, data=_dump(part), defaults=Scenario())
                return None
            except _DRAKE_ERRORS as err:
                return err

        raise ScenarioError(f"{where}: {_locate(Scenario, raw, '', refused, e)}") from None


_DRAKE_ERRORS = (RuntimeError, ValueError, TypeError, AssertionError, AttributeError, KeyError)


def _locate(tp, raw, path: str, refused, error: Exception) -> str:
    """Why Drake refuses `raw` (of type `tp`, at `path`): the innermost
    part it still refuses on its own. `refused(v)` puts v back in its place
    in the scenario and returns Drake's error, or None."""
    schema = _schema_of(tp)
    where = path or "scenario"
    if isinstance(raw, _Tagged) and not (isinstance(schema, tuple) and schema[0] == "variant"):
        return f"{where}: a tag ('{raw.tag}') is only for a choice of types (e.g. rotation: !Rpy)"
    if isinstance(schema, tuple) and schema[0] == "variant":
        names = {getattr(a, "__name__", str(a)): a for a in schema[1]}
        if isinstance(raw, _Tagged):
            alt = names.get(raw.tag[1:])
            if alt is None:
                return (f"{where}: unknown tag '{raw.tag}'; valid tags: "
                        + ", ".join("!" + n for n in names if not n.startswith("_")))
            return _locate(alt, raw.value, path, lambda v: refused(_Tagged(raw.tag, v)), error)
        return _locate(schema[1][0], raw, path, refused, error)  # untagged: Drake reads the first alternative
    if isinstance(schema, tuple) and schema[0] == "list":
        if not isinstance(raw, list):
            return f"{where} must be a list, got {raw!r}"
        for i, item in enumerate(raw):
            e = refused([item])
            if e is not None:
                return _locate(typing.get_args(_unoptional(tp))[0], item, f"{path}[{i}]", lambda v: refused([v]), e)
    elif isinstance(schema, tuple) and schema[0] == "dict":
        if not isinstance(raw, dict):
            return f"{where} must be a mapping of names, got {raw!r}"
        for k, item in raw.items():
            e = refused({k: item})
            if e is not None:
                return _locate(typing.get_args(_unoptional(tp))[1], item, f"{path}.{k}",
                               lambda v, k=k: refused({k: v}), e)
    elif schema is not None:
        if not isinstance(raw, dict):
            return f"{where} must be a mapping of keys, got {raw!r}"
        fields = _fields_of(schema)
        for key in raw:
            if key not in fields:
                at = f"{path}.{key}" if path else str(key)
                return (f"unknown scenario key '{at}'; valid keys{' under ' + path if path else ''}: "
                        + ", ".join(fields))
        for key, item in raw.items():
            e = refused({key: item})
            if e is not None:
                return _locate(fields[key], item, f"{path}.{key}" if path else str(key),
                               lambda v, key=key: refused({key: v}), e)
    return f"{where}: {error}"


def _unoptional(tp):
    if typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def _parse_yaml(text: str, where: str):
    """YAML text (Drake's tags kept), with errors that name where, the line and the problem."""
    try:
        loader = _TagLoader(text)
        try:
            node = loader.get_single_node()
            if node is None:
                return None
            _check_depth(node, where)
            return loader.construct_document(node)
        finally:
            loader.dispose()
    except RecursionError:
        raise ScenarioError(f"{where}: YAML nested too deeply (a scenario needs fewer than {MAX_YAML_DEPTH} "
                            "levels)") from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        at = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "somewhere"
        raise ScenarioError(f"{where}: {at}: malformed YAML: {e.problem or e.context}") from None
    except yaml.YAMLError as e:
        raise ScenarioError(f"{where}: malformed YAML: {e}") from None


def _check_depth(root, where: str) -> None:
    stack = [(root, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_YAML_DEPTH:
            raise ScenarioError(f"{where}: line {node.start_mark.line + 1}: YAML nested more than {MAX_YAML_DEPTH} "
                                "levels deep")
        if isinstance(node, yaml.MappingNode):
            stack.extend((v, depth + 1) for _, v in node.value)
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((v, depth + 1) for v in node.value)


def _read_yaml(path: Path):
    """The file's YAML, with errors that name the file, the line and the problem."""
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        line = path.read_bytes()[:e.start].count(b"\n") + 1
        raise ScenarioError(f"{path}: line {line}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    return _parse_yaml(text, str(path))


def scenario_names(scenario_file: str | Path) -> list[str]:
    """The names of the scenarios in a scenario file, in file order."""
    raw = _read_yaml(Path(scenario_file)) or {}
    if not isinstance(raw, dict):
        raise ScenarioError(f"{scenario_file}: a scenario file maps scenario names to scenarios")
    return [k for k in raw if isinstance(k, str)]


def load_scenario(
    scenario_file: str | Path | None = None,
    scenario_name: str | None = None,
    scenario_text: str = "{}",
) -> Scenario:
    """Loads a named scenario from a file, applies a YAML overlay, validates.

    Drake's `yaml_load_typed` reads the file itself (`filename=`,
    `child_name=`), so Drake's YAML conventions hold, tags for its variant
    types included (`rotation: !Rpy {deg: [...]}`), and judges every key
    and type; what it refuses is an error naming the key's path (and for an
    unknown key the valid ones), where Drake's own names only the field.
    Then `Scenario.check` judges the ranges."""
    scenario = Scenario()
    if scenario_file is not None:
        path = Path(scenario_file)
        if path.is_dir():
            raise ScenarioError(f"scenario file '{path}' is a directory, not a YAML file")
        if not path.is_file():
            raise ScenarioError(f"scenario file '{path}' does not exist")
        raw = _read_yaml(path) or {}
        if not isinstance(raw, dict):
            raise ScenarioError(f"{path}: a scenario file maps scenario names to scenarios")
        if scenario_name is None:
            if len(raw) != 1:
                raise ScenarioError(
                    f"{path} holds {len(raw)} scenarios; pick one with --scenario_name: {', '.join(raw)}"
                )
            scenario_name = next(iter(raw))
        if scenario_name not in raw:
            raise ScenarioError(
                f"no scenario named '{scenario_name}' in {path}; it has: {', '.join(map(str, raw))}"
            )
        entry = raw[scenario_name] or {}
        expanded = _shorthands(entry)
        where = f"scenario '{scenario_name}' in {path}"
        if expanded is entry:
            try:
                scenario = yaml_load_typed(schema=Scenario, filename=str(path), child_name=scenario_name,
                                           defaults=scenario)
            except _DRAKE_ERRORS:
                _drake_load(expanded, scenario, where)  # names the key Drake refused
                raise
        else:  # a shorthand was expanded: Drake reads the expanded scenario
            scenario = _drake_load(expanded, scenario, where)
        scenario = _goal_paths_from(scenario, path.parent)
    elif scenario_name is not None:
        raise ScenarioError("--scenario_name needs --scenario_file")
    overlay = _parse_yaml(scenario_text, "--scenario_text") if scenario_text else None
    if overlay:
        if not isinstance(overlay, dict):
            raise ScenarioError(f"--scenario_text must be a mapping of scenario keys, got {overlay!r}")
        if "target" in overlay:  # an overlay's target replaces the scenario's whole, whatever kind either is
            scenario = dataclasses.replace(scenario, target=None)
        scenario = _drake_load(_shorthands(overlay), scenario, "--scenario_text")
        scenario = _goal_paths_from(scenario, Path.cwd())
    scenario.check()
    return scenario


def _goal_paths_from(scenario: Scenario, folder: Path) -> Scenario:
    """The target's goal file as an absolute path, a relative one taken
    from `folder`."""
    t = scenario.target
    if t is None or not t.goal_file:
        return scenario
    fixed = {k: str((folder / getattr(t, k)).resolve()) for k in ("point_cloud", "mesh", "taught")
             if getattr(t, k) and not Path(getattr(t, k)).is_absolute()}
    return dataclasses.replace(scenario, target=dataclasses.replace(t, **fixed)) if fixed else scenario


def _dump(raw) -> str:
    return yaml.dump(raw, Dumper=_TagDumper)


def _shorthands(raw):
    """`hardware: true` / `false` for `hardware: {enabled: ...}` (a new
    mapping when it expands one, the same object otherwise)."""
    if isinstance(raw, dict) and isinstance(raw.get("hardware"), bool):
        raw = dict(raw, hardware={"enabled": raw["hardware"]})
    return raw


def add_scenario_arguments(parser, hardware: bool = True) -> None:
    """The scenario flags every command takes: `--scenario_file` (default:
    none, the built-in defaults), `--scenario_name`, `--scenario_text`,
    `--lcm_url` and, with `hardware`, `--hardware`."""
    parser.add_argument("--scenario_file", default=None,
                        help="scenario YAML (default: none, the built-in defaults with --scenario_text on them)")
    parser.add_argument("--scenario_name", default=None)
    parser.add_argument("--scenario_text", default="{}", help="a YAML overlay on the scenario")
    if hardware:
        parser.add_argument("--hardware", action="store_true", help="the real cell over LCM")
    parser.add_argument("--lcm_url", default=None, help="the URL of every LCM bus (default: the scenario's lcm_buses)")


def scenario_from_arguments(args) -> Scenario:
    """The scenario those flags name (ScenarioError when it is malformed)."""
    scenario = load_scenario(args.scenario_file, args.scenario_name, args.scenario_text)
    return scenario.with_lcm_url(args.lcm_url) if args.lcm_url is not None else scenario
