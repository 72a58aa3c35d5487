"""dvc.yaml cannot drift from the code: every stage's deps cover its whole first-party import closure
(computed here from the imports with `ast`), every params section a stage tracks comes with the active
profile's override of it, the layers import one way with no loop inside a layer, no stage imports
another, and the models' directories are the catalog's. (tests/test_dvc_pipeline.py checks with a real
`dvc status` that editing one profile key stales exactly the stages that read it.)"""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path

import pytest

from stages.lib.catalog import CATALOG, made_by

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("stages", "truckvla", "pipeline")
LAYERS = {"pipeline": 2, "stages": 1, "truckvla": 0}  # a module imports only its own layer or lower ones
CMD = re.compile(r"^python -m (stages\.\w+)")


@cache
def dvc_stages() -> dict[str, dict]:
    """DVC's own reading of dvc.yaml (templating and the matrix resolved): stage name -> its cmd module,
    deps and params. Matrix members share their definition; one member stands for all."""
    from dvc.repo import Repo
    from dvc.stage import PipelineStage

    out = {}
    with Repo(str(REPO)) as repo:
        for stage in repo.index.stages:
            if not isinstance(stage, PipelineStage):
                continue
            name = stage.name.split("@")[0]
            if name in out:
                continue
            match = CMD.match(stage.cmd)
            assert match, f"dvc.yaml: stage {name}: cmd {stage.cmd!r} is not `python -m stages.<name>`"
            params = [key for dep in stage.deps if hasattr(dep, "params") for key in dep.params]
            deps = [dep.def_path for dep in stage.deps if not hasattr(dep, "params")]
            outs = [out.def_path for out in stage.outs]
            out[name] = {"module": match.group(1), "deps": deps, "params": params, "outs": outs}
    return out


def module_file(name: str) -> Path | None:
    path = REPO.joinpath(*name.split("."))
    if (path / "__init__.py").is_file():
        return path / "__init__.py"
    if path.with_suffix(".py").is_file():
        return path.with_suffix(".py")
    return None


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def imported(path: Path) -> frozenset[str]:
    """First-party modules a file imports (module-level and inside functions), as the import system
    resolves them: `from a.b import c` is a.b, and a.b.c when c is a module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    out = set()
    for name in names:
        parts = name.split(".")
        if parts[0] not in PACKAGES:
            continue
        for i in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__ and a/b/__init__ too
            if module_file(".".join(parts[:i])) is not None:
                out.add(".".join(parts[:i]))
    return frozenset(out)


@cache
def closure(module: str) -> frozenset[Path]:
    """Every first-party file that running `python -m <module>` can import."""
    seen: dict[str, Path] = {}
    todo = [p for i in range(1, len(module.split(".")) + 1) for p in [".".join(module.split(".")[:i])]]
    while todo:
        name = todo.pop()
        if name in seen or (path := module_file(name)) is None:
            continue
        seen[name] = path
        todo.extend(imported(path))
    return frozenset(seen.values())


def covered(path: Path, deps: list[str]) -> bool:
    rel = path.relative_to(REPO).as_posix()
    return any(rel == d or rel.startswith(d.rstrip("/") + "/") for d in deps)


def first_party_files() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))


@pytest.mark.parametrize("stage", sorted(dvc_stages()))
def test_stage_deps_cover_its_whole_first_party_import_closure(stage):
    s = dvc_stages()[stage]
    files = closure(s["module"])
    missing = sorted(p.relative_to(REPO).as_posix() for p in files if not covered(p, s["deps"]))
    assert not missing, (f"dvc.yaml: stage {stage} ({s['module']}) imports {', '.join(missing)} but does not "
                         f"list it under deps: add it (or its package directory)")


@pytest.mark.parametrize("stage", sorted(dvc_stages()))
def test_stage_code_deps_are_all_imported(stage):
    """No stale code dep: every code dep is, or holds, a file of the closure."""
    s = dvc_stages()[stage]
    files = closure(s["module"])
    for dep in s["deps"]:
        if dep.split("/")[0] in PACKAGES:
            assert any(covered(f, [dep]) for f in files), (
                f"dvc.yaml: stage {stage} lists {dep} but {s['module']} never imports it: remove it")


# Keys no profile may override (truckvla.config refuses): tracked without a profile override.
BASE_ONLY = ("shards", "orchestration.retrain.accepted_dir")


@pytest.mark.parametrize("stage", sorted(dvc_stages()))
def test_every_tracked_section_comes_with_the_profile_override_of_it(stage):
    params = dvc_stages()[stage]["params"]
    assert "profile" in params, f"dvc.yaml: stage {stage}: params must list `profile`"
    sections = {p.split(".")[0] for p in params
                if p != "profile" and p not in BASE_ONLY and not p.startswith("profiles.")}
    overrides = {p.split(".")[2] for p in params if p.startswith("profiles.")}
    assert all(len(p.split(".")) == 3 for p in params if p.startswith("profiles.")), (
        f"dvc.yaml: stage {stage}: track a profile's override as a whole section, "
        "profiles.<profile>.<section>")
    assert overrides == sections, (
        f"dvc.yaml: stage {stage}: tracks sections {sorted(sections)} but profile overrides "
        f"{sorted(overrides)}: add profiles.${{profile}}.<section> for {sorted(sections - overrides)}"
        f"{' and remove ' + str(sorted(overrides - sections)) if overrides - sections else ''}")
    assert {p.split(".")[1] for p in params if p.startswith("profiles.")} <= {"smoke", "default", "paper"}


def test_the_base_only_keys_are_the_ones_the_config_refuses_in_a_profile():
    from truckvla.config import BASE_ONLY as TOP_LEVEL

    assert {k for k in BASE_ONLY if "." not in k} == set(TOP_LEVEL)


def test_the_synth_and_embed_shards_are_matrix_members_over_the_shards_param():
    """One member per shard of params.yaml's base `shards`; every stage reading their outputs depends on
    all members (through the parent directories data/raw/synth/<corpus> and data/cache)."""
    import yaml

    from pipeline.dvc import stage_graph

    shards = yaml.safe_load((REPO / "params.yaml").read_text())["shards"]
    graph = stage_graph(REPO)
    groups = graph.independent_groups()
    for name in ("synth", "embed"):
        assert groups[name] == tuple(f"{name}@{k}" for k in shards)
        # independent of each other, with the same inputs: the flow starts them together
        assert len({graph.upstream[m] for m in groups[name]}) == 1
        assert not set(graph.upstream[groups[name][0]]) & set(groups[name])
    for stage in ("synth_report", "ingest", "score"):
        assert set(groups["synth"]) <= set(graph.upstream[stage]), stage
    for stage in ("base", "sft", "fvs", "eval", *groups["sweep"]):
        assert set(groups["embed"]) <= set(graph.upstream[stage]), stage


def test_the_layers_import_one_way_and_no_stage_imports_another():
    stage_modules = {s["module"] for s in dvc_stages().values()}
    for path in first_party_files():
        me = module_name(path)
        for other in imported(path):
            assert LAYERS[other.split(".")[0]] <= LAYERS[me.split(".")[0]], (
                f"{path.relative_to(REPO)} imports {other}: layers go pipeline -> stages -> truckvla only")
            if me in stage_modules and other in stage_modules and other != me:
                raise AssertionError(f"{path.relative_to(REPO)} (stage {me}) imports stage {other}: move "
                                     "what they share into a helper module of stages/")


def test_no_import_loop_inside_a_layer():
    import networkx as nx

    graph = nx.DiGraph()
    for path in first_party_files():
        me = module_name(path)
        graph.add_node(me)
        graph.add_edges_from((me, other) for other in imported(path)
                             if other != me and not me.startswith(other + "."))  # a package's own init
    cycles = list(nx.simple_cycles(graph))
    assert not cycles, f"import loops: {[' -> '.join([*c, c[0]]) for c in cycles[:5]]}"


def test_the_closure_finds_lazy_imports():
    """The closure follows imports inside functions too (the sweep imports its member module lazily)."""
    names = {p.relative_to(REPO).as_posix() for p in closure("stages.sweep")}
    assert "stages/lib/sweep_member.py" in names and "truckvla/evaluation.py" in names


def test_model_directories_in_dvc_yaml_are_the_catalogs():
    stages = dvc_stages()
    for stage in {m.stage for m in CATALOG if m.stage}:
        catalog = {m.directory.as_posix() for m in made_by(stage)}
        outs = {o for o in stages[stage]["outs"] if o.startswith("data/models/")}
        assert outs == catalog, (f"dvc.yaml: stage {stage} writes {sorted(outs)}; stages/lib/catalog.py says "
                                 f"{sorted(catalog)}")
    eval_deps = {d for d in stages["eval"]["deps"] if d.startswith("data/models/")}
    assert eval_deps == {m.directory.as_posix() for m in CATALOG if m.directory}


def test_each_model_name_is_defined_once_in_the_code():
    """A model name is a string literal only in stages/lib/catalog.py (docs and tests may mention it)."""
    for m in CATALOG:
        literal = re.compile(rf"[\"']{re.escape(m.name)}[\"']")
        where = [p.relative_to(REPO).as_posix() for p in first_party_files() if literal.search(p.read_text())]
        assert where == ["stages/lib/catalog.py"], f"model {m.name!r} is written as a string in {where}"


def _import_nodes(path: Path):
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            yield from ((a.name, []) for a in node.names if a.name.split(".")[0] in PACKAGES)


def test_stage_entry_modules_hold_only_main_and_nobody_imports_them():
    """A DVC entry module (`python -m stages.<name>`) defines main and nothing else; its work lives in
    stages/lib/, so no other code (truckvla, stages, pipeline, bench, experiments) imports an entry module.
    Tests may import one to run its main."""
    entries = {s["module"] for s in dvc_stages().values()}
    for module in entries:
        tree = ast.parse(module_file(module).read_text())
        defined = [n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef)]
        assigned = [t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets
                    if isinstance(t, ast.Name)]
        assert defined == ["main"] and not assigned, (
            f"{module}: an entry module holds only main (it defines {defined + assigned}): move the rest "
            "into stages/lib/")
    users = [*first_party_files(), *sorted((REPO / "bench").glob("*.py")),
             *sorted((REPO / "experiments").rglob("*.py"))]
    for path in users:
        for module, names in _import_nodes(path):
            hit = {module} | {f"{module}.{n}" for n in names}
            assert not hit & entries or module_name(path) == module, (
                f"{path.relative_to(REPO)} imports the stage entry module {sorted(hit & entries)}: import its "
                "work from stages/lib/ instead")


def test_bench_and_experiments_import_no_private_name():
    """bench/ and experiments/ use the packages' public names only (a leading underscore is private)."""
    for path in [*sorted((REPO / "bench").glob("*.py")), *sorted((REPO / "experiments").rglob("*.py"))]:
        for module, names in _import_nodes(path):
            private = [n for n in [*module.split("."), *names] if n.startswith("_") and n != "__future__"]
            assert not private, (f"{path.relative_to(REPO)} imports the private {private} from {module}: "
                                 "make it public where it is defined, or do without it")


INFERENCE = ("truckvla.evaluation", "truckvla.policy", "truckvla.closed_loop", "truckvla.serving")
TRAINING = ("truckvla/training.py", "truckvla/steer_training.py", "truckvla/loop.py")


@pytest.mark.parametrize("module", INFERENCE)
def test_inference_code_imports_no_training_code(module):
    """Rolling a model out (eval, the served policy, the closed loop) needs contexts and seeded noise
    (truckvla.contexts, truckvla.seeds), never the training loops or their kit."""
    files = {p.relative_to(REPO).as_posix() for p in closure(module)}
    assert not files & set(TRAINING), f"{module} imports {sorted(files & set(TRAINING))}"
