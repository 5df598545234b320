"""The package's import graph: no cycles, the layers of docs/architecture.md, nothing but
the entry points importing the host loop (swil_jax.train).

Reads the sources with `ast` (nothing is imported), so lazy imports inside functions count
as much as the ones at the top of a file. The block under a file's top-level
`if __name__ == "__main__":` runs only when the file is the `__main__` script (`python -m
swil_jax.train`); its imports belong to the node "<module> as __main__", an entry point.
"""
import ast
import pathlib
import sys

PACKAGE = "swil_jax"
ROOT = pathlib.Path(__file__).resolve().parent.parent / PACKAGE
# The only modules allowed to import swil_jax.train (the entry points above it), besides
# the `if __name__ == "__main__":` blocks.
TRAIN_IMPORTERS = {f"{PACKAGE}.cli", f"{PACKAGE}.__main__"}
SCRIPT = " as __main__"   # suffix of a file's `if __name__ == "__main__":` node

# docs/architecture.md's layer table, in its order (records first): a module imports only
# modules of its own layer or of an earlier one. Every module of the package is in exactly
# one layer (a new module must be placed here, and in the docs' table).
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("records", ("", "types", "config", "presets", "validation", "configdocs", "fileio",
                 "optim", "thirdparty_noise")),
    ("pure stages", ("replay", "sac", "demos", "rollout", "probe", "scripted")),
    ("contracts", ("pipeline",)),
    ("reward stages", ("rewards", "rewards.interface", "rewards.shaping", "rewards.spaces",
                       "rewards.sliced_wasserstein", "rewards.projection")),
    ("rewards", ("rewards.swil", "rewards.baselines")),
    ("learners", ("learners", "learners.offpolicy", "learners.ppo", "learners.bc")),
    ("algorithm table", ("algorithms",)),
    ("placement", ("sharding", "cpu_devices", "tracecache")),
    ("host I/O", ("checkpoint", "runlog", "runlock", "preempt", "policy", "plot", "render",
                  "importers", "brax_compat")),
    ("top", ("train",)),
    ("entry points", ("cli",)),
]
# A learner imports from rewards/ only the interface (never a reward),
# directly or through anything it imports.
LEARNERS, REWARDS = f"{PACKAGE}.learners", f"{PACKAGE}.rewards"
LEARNER_MAY_REACH = {REWARDS, f"{REWARDS}.interface"}


def _full(name: str) -> str:
  return f"{PACKAGE}.{name}" if name else PACKAGE


def _layer_of() -> dict[str, int]:
  out: dict[str, int] = {}
  for i, (_, names) in enumerate(LAYERS):
    for n in names:
      assert _full(n) not in out, f"{_full(n)} is in two layers"
      out[_full(n)] = i
  return out


def _module_name(path: pathlib.Path) -> str:
  parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
  if parts[-1] == "__init__":
    parts.pop()
  return ".".join(parts)


def _modules() -> dict[str, pathlib.Path]:
  return {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _target(name: str, modules: dict[str, pathlib.Path]) -> str | None:
  """The package module that `import name` loads last (name or its longest module prefix)."""
  while name:
    if name in modules:
      return name
    name = name.rpartition(".")[0]
  return None


def _is_main_guard(node: ast.stmt) -> bool:
  """`if __name__ == "__main__":` (either operand order)."""
  if not (isinstance(node, ast.If) and isinstance(node.test, ast.Compare)
          and len(node.test.ops) == 1 and isinstance(node.test.ops[0], ast.Eq)):
    return False
  sides = [node.test.left, *node.test.comparators]
  return ({type(x) for x in sides} == {ast.Name, ast.Constant}
          and {getattr(x, "id", None) for x in sides} >= {"__name__"}
          and {getattr(x, "value", None) for x in sides} >= {"__main__"})


def _imports(module: str, path: pathlib.Path, modules: dict[str, pathlib.Path]
             ) -> tuple[dict[str, int], dict[str, int]]:
  """{imported package module: first line} of every import in the file, at any depth: of
  the module, and of its top-level `if __name__ == "__main__":` blocks."""
  is_package = path.name == "__init__.py"
  tree = ast.parse(path.read_text(), str(path))
  out: dict[str, int] = {}
  script: dict[str, int] = {}

  def add(into: dict[str, int], name: str | None, line: int):
    target = _target(name, modules) if name else None
    if target is not None and target != module:
      into.setdefault(target, line)

  def scan(into: dict[str, int], root: ast.AST):
    for node in ast.walk(root):
      if isinstance(node, ast.Import):
        for alias in node.names:
          add(into, alias.name, node.lineno)
      elif isinstance(node, ast.ImportFrom):
        if node.level:   # relative: from . import x / from .x import y
          base = module if is_package else module.rpartition(".")[0]
          for _ in range(node.level - 1):
            base = base.rpartition(".")[0]
          source = f"{base}.{node.module}" if node.module else base
        else:
          source = node.module or ""
        for alias in node.names:   # `from pkg import submodule` imports the submodule
          full = f"{source}.{alias.name}"
          add(into, full if full in modules else source, node.lineno)
      elif (isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
            and node.args and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)):
        add(into, node.args[0].value, node.lineno)

  for stmt in tree.body:
    scan(script if _is_main_guard(stmt) else out, stmt)
  return out, script


def import_graph() -> dict[str, dict[str, int]]:
  """{module: {imported module: line}}, plus a node "<module> as __main__" for each file
  whose `if __name__ == "__main__":` block imports package modules."""
  modules = _modules()
  graph: dict[str, dict[str, int]] = {}
  for m, p in modules.items():
    graph[m], script = _imports(m, p, modules)
    if script:
      graph[m + SCRIPT] = script
  return graph


def _reachable(graph: dict[str, dict[str, int]], start: str) -> set[str]:
  """Every module that importing `start` loads: its imports, theirs, and the packages
  (`__init__.py`) above each of them."""
  seen: set[str] = set()
  todo = [start]
  while todo:
    m = todo.pop()
    for n in list(graph.get(m, {})) + [m.rpartition(".")[0]] * ("." in m):
      if n not in seen:
        seen.add(n)
        todo.append(n)
  return seen - {start}


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
  """One cycle [a, b, ..., a] of the directed graph, or None."""
  state: dict[str, int] = {}   # 1: on the DFS stack, 2: finished
  stack: list[str] = []

  def visit(m: str) -> list[str] | None:
    state[m] = 1
    stack.append(m)
    for n in sorted(graph.get(m, {})):
      if state.get(n) == 1:
        return stack[stack.index(n):] + [n]
      if n not in state:
        found = visit(n)
        if found:
          return found
    stack.pop()
    state[m] = 2
    return None

  for m in sorted(graph):
    if m not in state:
      found = visit(m)
      if found:
        return found
  return None


def _describe(cycle: list[str], graph: dict[str, dict[str, int]]) -> str:
  return " -> ".join(f"{a} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:])) + \
      f" -> {cycle[-1]}"


def test_the_graph_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
  pkg = tmp_path / PACKAGE
  (pkg / "sub").mkdir(parents=True)
  (pkg / "__init__.py").write_text("")
  (pkg / "a.py").write_text("def f():\n  from swil_jax import b\n"
                            "if __name__ == '__main__':\n  import swil_jax.sub.d\n")
  (pkg / "b.py").write_text("import swil_jax.sub.c as c\n")
  (pkg / "sub" / "__init__.py").write_text("")
  (pkg / "sub" / "c.py").write_text("from ..a import f\nfrom . import d\n")
  (pkg / "sub" / "d.py").write_text("")
  monkeypatch.setattr(sys.modules[__name__], "ROOT", pkg)
  graph = import_graph()
  assert set(graph["swil_jax.a"]) == {"swil_jax.b"}
  assert set(graph["swil_jax.a" + SCRIPT]) == {"swil_jax.sub.d"}   # the script's, not a's
  assert "swil_jax.b" + SCRIPT not in graph
  assert set(graph["swil_jax.b"]) == {"swil_jax.sub.c"}
  assert set(graph["swil_jax.sub.c"]) == {"swil_jax.a", "swil_jax.sub.d"}
  assert find_cycle(graph) == ["swil_jax.a", "swil_jax.b", "swil_jax.sub.c", "swil_jax.a"]
  assert _reachable(graph, "swil_jax.sub.d") == {"swil_jax.sub", "swil_jax"}
  assert _reachable(graph, "swil_jax.b") == {   # a's __main__ block is not part of a
      "swil_jax", "swil_jax.a", "swil_jax.sub", "swil_jax.sub.c", "swil_jax.sub.d"}


def test_no_import_cycles():
  graph = import_graph()
  assert len(graph) > 10, f"found only {sorted(graph)} under {ROOT}"
  cycle = find_cycle(graph)
  assert cycle is None, f"import cycle: {_describe(cycle, graph)}"


def test_only_the_entry_points_import_train():
  graph = import_graph()
  train = f"{PACKAGE}.train"
  importers = {m: lines[train] for m, lines in graph.items()
               if train in lines and m not in TRAIN_IMPORTERS and not m.endswith(SCRIPT)}
  assert not importers, (f"{train} is the host loop at the top; only {sorted(TRAIN_IMPORTERS)} "
                         f"may import it, but these do: "
                         + ", ".join(f"{m} (line {n})" for m, n in sorted(importers.items())))
  # `python -m swil_jax.train` runs the CLI from train.py's __main__ block.
  assert f"{PACKAGE}.cli" in graph.get(train + SCRIPT, {}), "train.py's __main__ must call cli"


def test_every_module_is_in_one_layer():
  layer = _layer_of()
  modules = set(_modules())
  assert not modules - layer.keys(), (f"modules in no layer of LAYERS (add them here and to "
                                      f"docs/architecture.md): {sorted(modules - layer.keys())}")
  missing = sorted(layer.keys() - modules)
  assert not missing, f"LAYERS names modules that do not exist: {missing}"


def test_imports_go_only_to_the_same_or_an_earlier_layer():
  layer = _layer_of()
  graph = import_graph()
  late = [f"{m} ({LAYERS[layer[m]][0]}) imports {n} ({LAYERS[layer[n]][0]}, line {line})"
          for m, lines in sorted(graph.items()) if not m.endswith(SCRIPT)
          for n, line in sorted(lines.items()) if layer[n] > layer[m]]
  assert not late, ("imports of a later layer (LAYERS, docs/architecture.md's table):\n  "
                    + "\n  ".join(late))


def test_learners_reach_only_the_reward_interface():
  graph = import_graph()
  learners = [m for m in graph if m.startswith(LEARNERS + ".") and not m.endswith(SCRIPT)]
  assert {f"{LEARNERS}.offpolicy", f"{LEARNERS}.ppo", f"{LEARNERS}.bc"} <= set(learners)
  bad = {m: sorted(n for n in _reachable(graph, m)
                   if (n == REWARDS or n.startswith(REWARDS + ".")) and n not in LEARNER_MAY_REACH)
         for m in learners}
  bad = {m: v for m, v in bad.items() if v}
  assert not bad, (f"a learner imports rewards only through {sorted(LEARNER_MAY_REACH)} (the "
                   f"reward comes in as an argument; train.py builds it from the table): {bad}")


def test_ruff_is_clean():
  """The lint rules of pyproject.toml's [tool.ruff] hold on the whole tree."""
  import shutil
  import subprocess
  root = pathlib.Path(__file__).resolve().parent.parent
  ruff = shutil.which("ruff") or str(pathlib.Path(sys.executable).parent / "ruff")
  out = subprocess.run([ruff, "check", "swil_jax", "tests", "experiments"], cwd=root,
                       capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stdout + out.stderr
