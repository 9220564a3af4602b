"""The package's floor plan (shared/DESIGN.md, "Layers"): every import, also one inside a
function, goes to a module of a lower layer (or of the same package below it), and no module
imports one that imports it back."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1] / "src" / "kpnerf_jax"

# From the bottom. A module may import modules of its own layer (no loops) and of lower ones.
LAYERS = [
  ("errors", "_util", "_xla", "_mjx", "_options"),
  ("config", "recipes"),
  ("render", "envs"),
  ("models",),
  ("data",),
  ("train",),
  ("eval", "control"),
  ("bench", "reproduce", "cli", "__init__", "__main__"),
]


def _module(path: pathlib.Path) -> str:
  parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _exists(name: str) -> bool:
  p = ROOT.parent / name.replace(".", "/")
  return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def import_graph() -> dict[str, set[str]]:
  """{module: the package modules it imports anywhere in its file}. `from pkg import sub` counts
  as importing pkg.sub (Python runs pkg's __init__ first, which is the package's own business)."""
  graph = {}
  for path in ROOT.rglob("*.py"):
    deps = set()
    for node in ast.walk(ast.parse(path.read_text())):
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("kpnerf_jax"):
        subs = [f"{node.module}.{a.name}" for a in node.names if _exists(f"{node.module}.{a.name}")]
        deps.update(subs)
        if len(subs) < len(node.names):
          deps.add(node.module)
      elif isinstance(node, ast.Import):
        deps.update(a.name for a in node.names if a.name.startswith("kpnerf_jax"))
    graph[_module(path)] = deps - {_module(path)}
  return graph


def layer(module: str) -> int:
  top = module.split(".")[1] if module != "kpnerf_jax" else "__init__"
  for i, names in enumerate(LAYERS):
    if top in names:
      return i
  raise AssertionError(f"{module} is in no layer: add its package to LAYERS")


def test_every_import_goes_down_the_layers():
  bad = [
    (m, d)
    for m, deps in import_graph().items()
    for d in deps
    if d != "kpnerf_jax" and layer(d) > layer(m)
  ]
  assert not bad, f"imports that go up a layer: {sorted(bad)}"


def test_no_module_imports_one_that_imports_it_back():
  graph = import_graph()

  def reach(start):
    seen, todo = set(), [start]
    while todo:
      for d in graph.get(todo.pop(), ()):
        if d not in seen:
          seen.add(d)
          todo.append(d)
    return seen

  loops = sorted(
    (m, d) for m in graph for d in graph[m] if "kpnerf_jax" not in (m, d) and m in reach(d)
  )
  assert not loops, f"import loops: {loops}"


def test_the_check_sees_a_lazy_import():
  """The graph reads imports inside functions too: train/dynamics.py imports train/vae.py only
  inside `load_encoder`."""
  src = (ROOT / "train" / "dynamics.py").read_text()
  assert "\nfrom kpnerf_jax.train.vae" not in src and "    from kpnerf_jax.train.vae" in src
  assert "kpnerf_jax.train.vae" in import_graph()["kpnerf_jax.train.dynamics"]
