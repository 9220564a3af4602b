"""kpnerf bench (bench.py): precision, render FLOPs and --against."""

import json

import numpy as np
import pytest

from kpnerf_jax.cli import main
from kpnerf_jax.train import render as train_lib


@pytest.mark.slow  # reset and render compiled at two precisions (14 s)
def test_frames_are_equal_at_default_and_highest_precision():
  """`kpnerf bench precision` (run by `make bench` on a GPU too): the same scenes rendered and
  stepped at the device's default and at highest matmul precision agree exactly."""
  from kpnerf_jax.bench import bench_precision

  res = bench_precision(tasks=("block",), scenes=2, size=16, steps=0, log=lambda s: None)
  (row,) = [r for r in res["rows"] if r["mode"] == "default"]
  assert (
    row["rgb_pixels_differing"] == 0
    and row["seg_pixels_differing"] == 0
    and row["qpos_max_abs_diff"] == 0
  )


@pytest.mark.slow
def test_bench_render_runs_and_counts_flops():
  """Rows per model x sampler with the points each network evaluates, the field's FLOPs (per
  point as `Field.trunk_flops` counts them), the matmul-rate fraction and the minutes per
  100,000 steps."""
  from kpnerf_jax.bench import bench_render
  from kpnerf_jax.models.fields import Field

  res = bench_render(
    "tiny",
    models=("nerf",),
    steps=1,
    repeats=1,
    dtypes=("float32",),
    samplers=("hierarchical", "proposal"),
    overrides={"field_n_fine": 16},
    log=lambda _: None,
  )
  hier, prop = res["rows"]
  assert (hier["sampler"], prop["sampler"]) == ("hierarchical", "proposal")
  assert hier["rays_per_step"] == 8 * 64 and hier["points_per_step"] == 8 * 64 * (32 + 16)
  assert (prop["points_per_step"], prop["proposal_points_per_step"]) == (8 * 64 * 16, 8 * 64 * 32)
  per_point = Field(kind="nerf", width=128, depth=4, pos_freqs=6, view_freqs=2).trunk_flops(0)
  assert hier["field_flops_per_step"] == 3 * per_point * hier["points_per_step"]
  for row in (hier, prop):
    assert row["rays_per_s"] > 0 and 0 < row["fraction_of_matmul_rate"]
    np.testing.assert_allclose(row["minutes_per_100k_steps"], 1e5 * row["step_seconds"] / 60)
  assert prop["proposal_flops_per_step"] > 0 == hier["proposal_flops_per_step"]


@pytest.mark.slow
def test_bench_render_against_a_copy_of_this_code(tmp_path, capsys):
  """`bench render --against DIR` with DIR/src a copy of this very code: both timed by one
  harness in subprocesses, old and new rays/s side by side; their ratio is near 1 (the same
  program, on a CPU shared with other work: within a factor 2), and both are in the JSON."""
  import pathlib
  import shutil

  src = pathlib.Path(train_lib.__file__).resolve().parents[2]
  shutil.copytree(src, tmp_path / "base" / "src", ignore=shutil.ignore_patterns("__pycache__"))
  out = tmp_path / "bench.json"
  args = ["bench", "render", "--models", "nerf", "--dtypes", "float32", "--steps", "2"]
  args += ["--repeats", "2", "--rounds", "2", "--against", str(tmp_path / "base")]
  assert main(args + ["--out", str(out)]) == 0
  printed = capsys.readouterr().out
  assert "old rays/s" in printed and "new rays/s" in printed
  res = json.loads(out.read_text())
  (cmp,) = res["comparison"]
  assert res["baseline_code"].startswith(str(tmp_path / "base" / "src"))
  assert (cmp["model"], cmp["dtype"], cmp["sampler"]) == ("nerf", "float32", "hierarchical")
  assert cmp["old_rays_per_s"] == res["baseline_rows"][0]["rays_per_s"]
  assert cmp["new_rays_per_s"] == res["rows"][0]["rays_per_s"]
  assert 0.5 < cmp["ratio"] < 2.0, cmp
  assert main(["bench", "render", "--against", str(tmp_path / "nothing")]) == 2
  assert "no src/kpnerf_jax there" in capsys.readouterr().err


# `bench profile`: the kernels booked by part of the model, bytes and FLOPs from the HLO.

_FWD = "jit(step)/jvp(vmap(SceneModel.render))/SceneModel._field/field"
_BWD = "jit(step)/transpose(jvp(vmap(SceneModel.render)))/SceneModel._field/field"
_ENC = "vmap(SceneModel.encode))/encoder/Backbone_0/Conv_1/conv_general_dilated"


@pytest.mark.parametrize(
  "op_name, part",
  [
    (f"jit(step)/jvp({_ENC}", "encoder forward"),
    (f"jit(step)/transpose(jvp({_ENC})", "encoder backward"),
    ("jit(step)/jvp(vmap(SceneModel.encode))/SceneModel.normalise/sub", "encoder forward"),
    (f"{_FWD}/trunk/trunk_1/dot_general", "trunk forward"),
    (f"{_FWD}/trunk/jit(relu)/max", "trunk forward"),
    (f"{_BWD}/trunk/trunk_2/dot_general", "trunk backward"),
    (f"{_FWD}/trunk_1/dot_general", "trunk forward"),  # before the trunk scope
    (f"{_FWD}/heads/rgb/dot_general", "heads"),
    (f"{_BWD}/heads/jit(softplus)/mul", "heads"),
    (f"{_BWD}/sigma/dot_general", "heads"),  # before the heads scope
    ("jit(step)/jvp(vmap(SceneModel.render))/SceneModel._field/jit(_where)/select_n", "heads"),
    (f"{_FWD}/field_inputs/positional_encoding/sin", "positional encoding"),
    (f"{_BWD}/field_inputs/sub", "positional encoding"),
    (f"{_FWD}/heads/positional_encoding/cos", "positional encoding"),
    ("jit(step)/jvp(vmap(SceneModel.render))/stratified_samples/jit(_uniform)/mul", "ray sampling"),
    ("jit(step)/jvp(vmap(SceneModel.render))/sample_pdf/reduce_sum", "ray sampling"),
    ("jit(step)/jvp(vmap(SceneModel.render))/sort_samples/sort", "ray sampling"),
    (
      "jit(step)/jvp(vmap(SceneModel.render))/SceneModel._field/SceneModel._points/mul",
      "ray sampling",
    ),
    ("jit(step)/jvp(vmap(SceneModel.render))/concatenate", "ray sampling"),
    (
      "jit(step)/jvp(vmap(SceneModel.render))/proposal/proposal/layer_0/dot_general",
      "proposal MLP",
    ),
    ("jit(step)/jvp(vmap(SceneModel.render))/proposal/sample_pdf/gather", "ray sampling"),
    ("jit(step)/jvp(vmap(SceneModel.render))/proposal/field_inputs/sin", "positional encoding"),
    ("jit(step)/transpose(jvp(vmap(SceneModel.render)))/interlevel_loss/mul", "loss"),
    ("jit(step)/jvp(vmap(SceneModel.render))/SceneModel._composite/composite/expm1", "compositing"),
    ("jit(step)/jvp()/sub", "loss"),
    ("jit(step)/transpose(jvp())/mul;jit(step)/transpose(jvp())/broadcast_in_dim", "loss"),
    ("jit(step)/jvp(jit(_std))/jit(_var)/reduce_sum", "loss"),
    ("jit(step)/sample_batch/vmap()/gather", "batch sampling"),
    ("jit(step)/jit(_threefry_fold_in)/_Conv.__call__/while", "random keys"),
    ("jit(step)/jit(_threefry_split)/while/body/closed_call/add", "random keys"),
    ("jit(step)/optimizer/jit(clip)/min", "optimiser"),
    ("reduce_sum;jit(step)/optimizer/add", "optimiser"),
    ("jit(step)/add", "unnamed"),
    ("reduce_sum", "unnamed"),
    ("", "unnamed"),
  ],
)
def test_op_part_names_the_part_of_an_op_name(op_name, part):
  """`op_part` from the op_names JAX writes into the step's HLO (the forward pass under jvp(),
  the backward under transpose(jvp()); flax's module and method names; the package's named
  scopes): each part of PROFILE_PARTS."""
  from kpnerf_jax.bench import PROFILE_PARTS, op_part

  assert op_part(op_name) == part and part in {p for p, _ in PROFILE_PARTS}


def test_hlo_costs_count_a_matmul_and_a_convolution_by_hand():
  """`hlo_costs` of small compiled programs: a (64, 48) x (48, 32) float32 matmul is 2 M N K
  FLOPs and reads and writes 4 (MK + KN + MN) bytes; a batched one 2 B M N K; a 3 x 3 VALID
  convolution of 2 16 x 16 x 4 images into 8 channels 2 x (its output's elements) x 3 x 3 x 4.
  XLA's own cost analysis agrees. bf16 is 2 bytes a number, pred 1, a tuple its arrays' sum."""
  import jax
  import jax.numpy as jnp

  from kpnerf_jax.bench import hlo_costs, shape_bytes

  def costs(fn, *args):
    compiled = jax.jit(fn).lower(*args).compile()
    _, table = hlo_costs(compiled.as_text())
    xla = compiled.cost_analysis()
    xla = xla[0] if isinstance(xla, (list, tuple)) else xla
    flops = sum(r["flops"] for r in table.values())
    other = sum(r["other_flops"] for r in table.values())
    return flops, sum(r["bytes"] for r in table.values()), xla, other

  M, K, N = 64, 48, 32
  a, b = jnp.ones((M, K)), jnp.ones((K, N))
  flops, nbytes, xla, _ = costs(lambda x, y: x @ y, a, b)
  assert flops == 2 * M * N * K == xla["flops"]
  assert nbytes == 4 * (M * K + K * N + M * N) == xla["bytes accessed"]

  # A CPU multiplies bfloat16 in float32: the converts' bytes and FLOPs count too, as XLA's do.
  B = 3
  a16, b16 = jnp.ones((B, M, K), jnp.bfloat16), jnp.ones((B, K, N), jnp.bfloat16)
  flops, nbytes, xla, other = costs(lambda x, y: jnp.einsum("bmk,bkn->bmn", x, y), a16, b16)
  assert flops == 2 * B * M * N * K and flops + other == xla["flops"]
  assert nbytes == xla["bytes accessed"]

  img, ker = jnp.ones((2, 16, 16, 4)), jnp.ones((3, 3, 4, 8))
  conv = lambda x, w: jax.lax.conv_general_dilated(  # noqa: E731
    x, w, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
  )
  flops, _, xla, _ = costs(conv, img, ker)
  assert flops == 2 * (2 * 14 * 14 * 8) * (3 * 3 * 4) == xla["flops"]
  assert shape_bytes("(f32[8,2]{1,0}, bf16[3]{0}, pred[5], s32[])") == 64 + 6 + 5 + 4


# A GPU step's optimised HLO, in brief: a Triton GEMM fusion (the trunk's forward matmul), a
# cuBLAS call with its s8 workspace (its backward), an elementwise fusion of the heads, a copy,
# and a while loop of 4 trips whose body holds the optimiser's update.
_GPU_HLO = (
  """HloModule jit_step, is_scheduled=true

%fused_dot (param_0: bf16[256,64], param_1: f32[64,32]) -> bf16[256,32] {
  %param_0 = bf16[256,64]{1,0} parameter(0)
  %param_1 = f32[64,32]{1,0} parameter(1)
  %convert.1 = bf16[64,32]{1,0} convert(%param_1), metadata={op_name="FWD/trunk/convert"}
  ROOT %dot.1 = bf16[256,32]{1,0} dot(%param_0, %convert.1), lhs_contracting_dims={1}, \
rhs_contracting_dims={0}, metadata={op_name="FWD/trunk/trunk_0/dot_general"}
}

%fused_relu (param_0.1: bf16[256,32]) -> bf16[256,32] {
  %param_0.1 = bf16[256,32]{1,0} parameter(0)
  %constant.1 = bf16[] constant(0)
  %broadcast.1 = bf16[256,32]{1,0} broadcast(%constant.1), dimensions={}
  ROOT %maximum.1 = bf16[256,32]{1,0} maximum(%param_0.1, %broadcast.1), \
metadata={op_name="FWD/heads/jit(relu)/max"}
}

%body (p: (s32[], f32[64,32])) -> (s32[], f32[64,32]) {
  %p = (s32[], f32[64,32]{1,0}) parameter(0)
  %i = s32[] get-tuple-element(%p), index=0
  %v = f32[64,32]{1,0} get-tuple-element(%p), index=1
  %add.2 = f32[64,32]{1,0} add(%v, %v), metadata={op_name="jit(step)/optimizer/add"}
  ROOT %t = (s32[], f32[64,32]{1,0}) tuple(%i, %add.2)
}

%cond (q: (s32[], f32[64,32])) -> pred[] {
  %q = (s32[], f32[64,32]{1,0}) parameter(0)
  ROOT %lt = pred[] constant(true)
}

ENTRY %main (w: f32[64,32], x: bf16[256,64]) -> f32[64,32] {
  %w = f32[64,32]{1,0} parameter(0), metadata={op_name="w"}
  %x = bf16[256,64]{1,0} parameter(1), metadata={op_name="x"}
  %gemm_fusion = bf16[256,32]{1,0} fusion(%x, %w), kind=kCustom, calls=%fused_dot, \
metadata={op_name="FWD/trunk/trunk_0/dot_general"}
  %loop_fusion = bf16[256,32]{1,0} fusion(%gemm_fusion), kind=kLoop, calls=%fused_relu
  %custom-call.1 = (f32[64,32]{1,0}, s8[4194304]{0}) custom-call(%x, %loop_fusion), \
custom_call_target="__cublas$gemm", metadata={op_name="BWD/trunk/trunk_0/dot_general"}, \
backend_config={"gemm_backend_config":{"dot_dimension_numbers":{"lhs_contracting_dimensions":\
["0"],"rhs_contracting_dimensions":["0"],"lhs_batch_dimensions":[],"rhs_batch_dimensions":[]}}}
  %g = f32[64,32]{1,0} get-tuple-element(%custom-call.1), index=0
  %copy.1 = f32[64,32]{0,1} copy(%g)
  %zero = s32[] constant(0)
  %init = (s32[], f32[64,32]{1,0}) tuple(%zero, %copy.1)
  %while.1 = (s32[], f32[64,32]{1,0}) while(%init), condition=%cond, body=%body, \
backend_config={"known_trip_count":{"n":"4"}}
  ROOT %out = f32[64,32]{1,0} get-tuple-element(%while.1), index=1
}
""".replace("FWD", _FWD)
  .replace("BWD", _BWD)
  .replace("\\\n", "")
)


def _gpu_trace(events):
  """A Chrome trace of a GPU: its stream line, a line derived from it (XLA Ops: repeats the
  stream's time, never booked) and the host's python line, with `events` (name, hlo_op, ts, dur)
  on the stream and each again on the derived line."""
  meta = [
    {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0 NVIDIA H100"}},
    {"ph": "M", "pid": 1, "tid": 7, "name": "thread_name", "args": {"name": "Stream #7(Compute)"}},
    {"ph": "M", "pid": 1, "tid": 9, "name": "thread_name", "args": {"name": "XLA Ops"}},
    {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/host:CPU"}},
    {"ph": "M", "pid": 2, "tid": 1, "name": "thread_name", "args": {"name": "python"}},
  ]
  spans = []
  for name, op, ts, dur in events:
    args = {"hlo_module": "jit_step", "hlo_op": op} if op else {}
    spans.append({"ph": "X", "pid": 1, "tid": 7, "ts": ts, "dur": dur, "name": name, "args": args})
    spans.append({"ph": "X", "pid": 1, "tid": 9, "ts": ts, "dur": dur, "name": op, "args": args})
  spans.append({"ph": "X", "pid": 2, "tid": 1, "ts": 0, "dur": 999, "name": "PjitFunction(step)"})
  return {"traceEvents": meta + spans}


def test_summarise_trace_books_a_gpu_trace_by_part():
  """The GPU's kernels booked to their instructions' parts, per step: the GEMM fusion and the
  cuBLAS call by their matmuls' op_names, with 2 M N K FLOPs each (the cuBLAS call's from its
  backend config) and bytes from the shapes (its workspace not counted); an unnamed fusion by
  the instruction it feeds from (its kernel found by name: no hlo_op); the copy by its opcode, a memcpy by its name; the loop body's
  add 4 times; a command buffer (no instruction of the HLO) unnamed; the derived line and the
  host not at all. GB/s and TFLOP/s from the parts' bytes and FLOPs over their time."""
  from kpnerf_jax.bench import hlo_costs, summarise_trace

  module, costs = hlo_costs(_GPU_HLO)
  assert module == "jit_step" and set(costs) >= {"gemm_fusion", "custom-call.1", "add.2"}
  assert costs["gemm_fusion"]["flops"] == 2 * 256 * 32 * 64 == costs["custom-call.1"]["flops"]
  assert costs["gemm_fusion"]["bytes"] == 2 * 256 * 64 + 4 * 64 * 32 + 2 * 256 * 32
  assert costs["custom-call.1"]["bytes"] == 2 * 256 * 64 + 2 * 256 * 32 + 4 * 64 * 32
  assert costs["add.2"]["bytes"] == 4 * 3 * 64 * 32 * 4 and costs["add.2"]["runs"] == 4
  assert costs["loop_fusion"]["part"] == "heads" and costs["copy.1"]["part"] == "copies/transposes"
  steps = 2
  events = []
  for s in range(steps):
    t = 1000.0 * s
    events += [
      ("sm90_gemm_fusion", "gemm_fusion", t, 40.0),
      ("loop_fusion", "", t + 50, 10.0),  # no hlo_op: named after its instruction
      ("sm90_xmma_gemm_bf16", "custom-call.1", t + 60, 30.0),
      ("splitKreduce", "custom-call.1", t + 90, 5.0),
      ("copy_kernel", "copy.1", t + 100, 3.0),
      ("Memcpy DtoD", "", t + 110, 2.0),
      ("add_kernel", "add.2", t + 120, 1.0),
      ("command_buffer_kernel", "command_buffer_3", t + 130, 9.0),
    ]
  res = summarise_trace(_gpu_trace(events), _GPU_HLO, steps)
  parts = {p["part"]: p for p in res["parts"]}
  assert res["device_us_per_step"] == pytest.approx(100.0)
  assert {k: parts[k]["us_per_step"] for k in parts} == pytest.approx(
    {
      "trunk forward": 40.0,
      "trunk backward": 35.0,
      "heads": 10.0,
      "copies/transposes": 5.0,
      "optimiser": 1.0,
      "unnamed": 9.0,
    }
  )
  assert res["unnamed_fraction"] == pytest.approx(0.09)
  fwd = parts["trunk forward"]
  assert fwd["flops"] == 2 * 256 * 32 * 64 and fwd["fraction"] == pytest.approx(0.4)
  assert fwd["tflops"] == pytest.approx(fwd["flops"] / 40e-6 / 1e12)
  assert fwd["gbps"] == pytest.approx(fwd["bytes"] / 40e-6 / 1e9)
  assert res["by_kind_us_per_step"]["trunk forward"] == pytest.approx(40.0)  # the old keys
  assert res["top_ops"][0]["op"] == "gemm_fusion" and res["top_ops"][0]["kind"] == "trunk forward"


def test_trace_kernels_takes_self_time_of_nested_cpu_thunks():
  """On a CPU the thunks of a loop and of a call hold their bodies' events on the same line:
  each event is booked its own time less its children's (no double counting); events of
  another module and host events without an instruction are left out."""
  from kpnerf_jax.bench import trace_kernels

  def ev(op, ts, dur, tid=1, module="jit_step"):
    args = {"hlo_op": op, "hlo_module": module} if op else {}
    return {"ph": "X", "pid": 5, "tid": tid, "ts": ts, "dur": dur, "name": op or "py", "args": args}

  trace = {
    "traceEvents": [
      {"ph": "M", "pid": 5, "name": "process_name", "args": {"name": "/host:CPU"}},
      ev("while.1", 0, 100),
      ev("body_fusion", 10, 30),
      ev("call.1", 50, 40),
      ev("inner", 55, 20),
      ev("after", 100, 5),
      ev("other_module_op", 0, 50, tid=2, module="jit_init"),
      ev("", 0, 500, tid=3),
    ]
  }
  got = {op: us for op, _, us in trace_kernels(trace, "jit_step")}
  assert got == {"while.1": 30, "body_fusion": 30, "call.1": 20, "inner": 20, "after": 5}


def test_a_cpu_profile_of_a_small_step_names_its_kernels(tmp_path):
  """A real jax.profiler trace on this CPU of a small step shaped like train-render's (a field's
  trunk, its gradient, the optimiser's update), summarised with the step's optimised HLO: the
  parts of its kernels, next to nothing unnamed, the matmuls' FLOPs (forward and the weight's
  gradient: 2 x 2 M N K) and the bytes near XLA's own count."""
  import gzip

  import jax
  import jax.numpy as jnp

  from kpnerf_jax.bench import summarise_trace

  def loss(w, x):
    with jax.named_scope("field"), jax.named_scope("trunk"):
      h = jnp.tanh(x @ w)
    return jnp.mean(h**2)

  @jax.jit
  def step(w, x):
    g = jax.grad(loss)(w, x)
    with jax.named_scope("optimizer"):
      return w - 0.1 * g

  M, K, N = 512, 64, 128
  w, x = jnp.ones((K, N)) / K, jnp.ones((M, K))
  compiled = step.lower(w, x).compile()
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  w = step(w, x).block_until_ready()
  steps = 3
  with jax.profiler.trace(str(tmp_path)):
    for _ in range(steps):
      w = step(w, x)
    w.block_until_ready()
  (trace_file,) = tmp_path.rglob("*.trace.json.gz")
  with gzip.open(trace_file) as f:
    res = summarise_trace(json.load(f), compiled.as_text(), steps)
  parts = {p["part"]: p for p in res["parts"]}
  assert {"trunk forward", "trunk backward", "optimiser"} <= set(parts), parts
  assert res["device_us_per_step"] > 0 and res["unnamed_fraction"] < 0.1, res["parts"]
  assert res["hlo_flops_per_step"] == 2 * (2 * M * N * K)
  assert 0.8 < res["hlo_bytes_per_step"] / cost["bytes accessed"] < 1.25
  assert sum(p["fraction"] for p in res["parts"]) == pytest.approx(1.0)


def test_command_buffers_off_reads_the_last_flag():
  """XLA takes a flag's last value: command buffers are off where it is empty (a quoted '' is
  not empty: two characters that name no command)."""
  from kpnerf_jax.bench import NO_COMMAND_BUFFERS, command_buffers_off

  assert command_buffers_off(NO_COMMAND_BUFFERS)
  assert command_buffers_off(f"--xla_gpu_enable_command_buffer=FUSION {NO_COMMAND_BUFFERS}")
  assert not command_buffers_off(f"{NO_COMMAND_BUFFERS} --xla_gpu_enable_command_buffer=FUSION")
  assert not command_buffers_off("--xla_gpu_enable_command_buffer=''")
  assert not command_buffers_off("")


@pytest.mark.slow  # the tiny step compiled in a subprocess, 4 steps run (30-90 s on 2 cores)
def test_bench_profile_books_the_tiny_step_by_part(tmp_path):
  """`bench profile` of the tiny kpnerf step on this CPU, in its subprocess with command buffers
  off (the flag harmless here): the flags recorded, the parts of the model each with device
  time, under 10% of it unnamed, the parts' bytes and FLOPs within a few percent of XLA's cost
  analysis, the old keys still there, the trace and the HLO kept in out_dir."""
  from kpnerf_jax.bench import NO_COMMAND_BUFFERS, bench_profile

  lines = []
  res = bench_profile(
    "tiny",
    "kpnerf",
    bf16=False,
    steps=1,
    out_dir=str(tmp_path / "p"),
    timing_steps=1,
    timing_repeats=1,
    log=lines.append,
  )
  assert NO_COMMAND_BUFFERS in res["xla_flags"] and res["command_buffers"] is False
  parts = {p["part"]: p for p in res["parts"]}
  for name in ("encoder forward", "encoder backward", "positional encoding", "trunk forward"):
    assert parts[name]["us_per_step"] > 0, parts
  for name in ("trunk backward", "heads", "compositing", "optimiser", "batch sampling"):
    assert parts[name]["us_per_step"] > 0, parts
  assert res["unnamed_fraction"] < 0.1
  assert 0.9 < res["hlo_bytes_ratio_to_xla"] < 1.1 and 0.9 < res["hlo_flops_ratio_to_xla"] < 1.1
  # the backward pass: the weights' gradients and the inputs' (but the points', which need none)
  fwd, bwd = parts["trunk forward"]["flops"], parts["trunk backward"]["flops"]
  assert 1.9 * fwd < bwd <= 2 * fwd
  for key in ("step_seconds", "xla_flops_per_step", "xla_bytes_accessed_per_step", "trace"):
    assert key in res
  assert set(res["trace"]["by_kind_fraction"]) == set(parts)
  assert any(line.lstrip().startswith("trunk forward") for line in lines), lines
  assert (tmp_path / "p" / "hlo.txt.gz").exists() and res["trace_file"]


# Issue 49: where the device idles, the step's control flow, variants and steps per call.


def _timeline_events(steps: int, extra_in_last: bool = False):
  """The kernels of `test_summarise_trace_books_a_gpu_trace_by_part`, `steps` steps 1000 us
  apart; with `extra_in_last` the last step launches one more kernel."""
  events = []
  for s in range(steps):
    t = 1000.0 * s
    events += [
      ("sm90_gemm_fusion", "gemm_fusion", t, 40.0),
      ("loop_fusion", "", t + 50, 10.0),  # 10 us after the GEMM
      ("sm90_xmma_gemm_bf16", "custom-call.1", t + 60, 30.0),
      ("splitKreduce", "custom-call.1", t + 90, 5.0),  # 5 us: not short
      ("copy_kernel", "copy.1", t + 100, 3.0),  # short, 5 us after the last
      ("Memcpy DtoD", "", t + 110, 2.0),  # short, 7 us after
      ("add_kernel", "add.2", t + 120, 1.0),  # short, 8 us after
      ("command_buffer_kernel", "command_buffer_3", t + 130, 9.0),  # 9 us after
    ]
  if extra_in_last:
    events.append(("add_kernel", "add.2", 1000.0 * (steps - 1) + 145, 1.0))
  return events


def test_the_trace_timeline_splits_idle_time_within_and_between_steps():
  """`trace_timeline` (in summarise_trace's 'timeline'): per step 8 kernels, 3 under 5 us; busy
  100 us (the kernels' union) of a 139 us span, so 39 us idle within the step, the largest gap
  (10 us) after the GEMM; between steps, from the last kernel's end (139) to the next step's
  first (1000): 861 us. Steps of the same kernels split in equal chunks; a step that launches
  more splits at the largest gaps instead, with the same idle between steps."""
  from kpnerf_jax.bench import summarise_trace, trace_timeline

  res = summarise_trace(_gpu_trace(_timeline_events(3)), _GPU_HLO, 3)
  tl = res["timeline"]
  assert tl["split"] == "equal_chunks" and tl["steps_found"] == 3
  assert tl["kernels_per_step"] == 8 and tl["short_kernels_per_step"] == 3
  assert tl["short_kernels_us_per_step"] == pytest.approx(6.0)
  assert tl["busy_us_per_step"] == pytest.approx(100.0)
  assert tl["busy_us_per_step"] == pytest.approx(res["device_us_per_step"])  # no overlap here
  assert tl["step_span_us"] == pytest.approx(139.0)
  assert tl["idle_within_steps_us_per_step"] == pytest.approx(39.0)
  assert tl["idle_within_fraction"] == pytest.approx(39.0 / 139.0)
  assert tl["idle_between_steps_us"] == pytest.approx(861.0)
  top = tl["top_gaps_within_steps"][0]
  assert (top["after"], top["before"], top["us_per_step"]) == ("gemm_fusion", "loop_fusion", 10.0)
  assert top["count_per_step"] == 1
  uneven = trace_timeline(_gpu_trace(_timeline_events(3, extra_in_last=True)), "jit_step", 3)
  assert uneven["split"] == "largest_gaps" and uneven["steps_found"] == 3
  assert uneven["kernels_per_step"] == pytest.approx(25 / 3)
  assert uneven["idle_between_steps_us"] == pytest.approx(861.0)
  # overlapping kernels (two streams): the union is busy, no gap between them
  two = trace_timeline(_gpu_trace([("a", "a", 0, 10.0), ("b", "b", 5, 10.0)]), "jit_step", 1)
  assert two["busy_us_per_step"] == 15 and two["idle_within_steps_us_per_step"] == 0
  assert two["idle_between_steps_us"] is None
  assert trace_timeline({"traceEvents": []}, "jit_step", 2)["kernels_per_step"] == 0


def test_steps_per_call_books_the_trace_and_the_hlo_per_train_step():
  """summarise_trace(..., steps_per_call=2): a trace of 3 executions of a module that runs 2
  train steps each: the device time, bytes and FLOPs per train step are half those per
  execution; the timeline stays per execution."""
  from kpnerf_jax.bench import summarise_trace

  per_exec = summarise_trace(_gpu_trace(_timeline_events(3)), _GPU_HLO, 3)
  per_step = summarise_trace(_gpu_trace(_timeline_events(3)), _GPU_HLO, 3, steps_per_call=2)
  assert per_step["device_us_per_step"] == pytest.approx(per_exec["device_us_per_step"] / 2)
  assert per_step["hlo_bytes_per_step"] == pytest.approx(per_exec["hlo_bytes_per_step"] / 2)
  assert per_step["hlo_flops_per_step"] == pytest.approx(per_exec["hlo_flops_per_step"] / 2)
  assert per_step["timeline"] == per_exec["timeline"] and per_step["steps_per_call"] == 2


def test_hlo_control_flow_counts_loops_trips_and_conditionals():
  """`hlo_control_flow`: the brief GPU HLO's one loop of 4 known trips; and a compiled program
  with a fori_loop of 5 trips (known), a data-dependent while loop (unknown trip count: on a GPU
  a device-to-host copy an iteration) inside a lax.cond's branch, and the cond itself."""
  import jax
  import jax.numpy as jnp

  from kpnerf_jax.bench import hlo_control_flow

  flow = hlo_control_flow(_GPU_HLO)
  assert (flow["while_loops"], flow["while_loops_unknown_trip_count"]) == (1, 0)
  assert flow["while_iterations"] == 4 and flow["conditionals"] == 0
  assert flow["loops"][0]["trip_count"] == 4 and flow["loops"][0]["runs"] == 1

  def fn(x):
    x = jax.lax.fori_loop(0, 5, lambda i, v: jnp.sin(v) + i, x)
    halve = lambda v: jax.lax.while_loop(lambda u: u.sum() > 1.0, lambda u: u / 2, v)  # noqa: E731
    return jax.lax.cond(x.sum() > 0, halve, lambda v: v - 1.0, x)

  text = jax.jit(fn).lower(jnp.ones(8)).compile().as_text()
  flow = hlo_control_flow(text)
  trips = sorted((r["trip_count"] is None, r["trip_count"]) for r in flow["loops"])
  assert flow["while_loops"] == 2 and trips == [(False, 5), (True, None)], flow["loops"]
  assert flow["while_loops_unknown_trip_count"] == 1 and flow["while_iterations"] == 5
  assert flow["conditionals"] == 1 and flow["conditional_runs"] == 1
  assert flow["unknown_trip_count_runs"] == pytest.approx(0.5)  # in one of the cond's 2 branches


def test_parse_variants_reads_name_key_value_lists():
  from kpnerf_jax import KpnerfError
  from kpnerf_jax.bench import parse_variants

  got = parse_variants(
    ["base", "spc8=steps_per_call:8", "both=steps_per_call:8, field_remat:trunk_dots", "x="]
  )
  assert got == {
    "base": {},
    "spc8": {"steps_per_call": 8},
    "both": {"steps_per_call": 8, "field_remat": "trunk_dots"},
    "x": {},
  }
  assert parse_variants(["f=field_bf16:true,lr:0.5"]) == {"f": {"field_bf16": True, "lr": 0.5}}
  for bad, what in [
    (["a", "a=steps_per_call:2"], "given twice"),
    (["=steps_per_call:2"], "give it a name"),
    (["a=steps_per_call"], "is not key:value"),
    (["a=:3"], "is not key:value"),
  ]:
    with pytest.raises(KpnerfError, match=what):
      parse_variants(bad)


def test_seconds_per_step_divides_by_the_steps_run():
  """`_seconds_per_step` of a function of 4 steps a call (10 ms a call): ceil(10 / 4) = 3 calls a
  batch, about 2.5 ms per step; one step a call: 10 calls a batch."""
  import time

  import jax.numpy as jnp

  from kpnerf_jax.bench import _seconds_per_step

  calls = []

  def step_fn(state, data):
    calls.append(1)
    time.sleep(0.01)
    return state, {"train/loss": jnp.zeros(())}

  sec = _seconds_per_step(step_fn, 0, None, steps=10, repeats=2, per_call=4)
  assert len(calls) == 3 * (1 + 1 + 2)  # warm-up batch, _time's warm-up, 2 repeats
  assert 0.0025 <= sec < 0.0025 * 2.5, sec
  calls.clear()
  sec = _seconds_per_step(step_fn, 0, None, steps=10, repeats=1)
  assert len(calls) == 10 * 3 and 0.01 <= sec < 0.025


_VARIANT_SMALL = dict(
  frames_per_step=2,
  rays_per_frame=16,
  field_width=16,
  field_depth=2,
  field_pos_freqs=2,
  field_kp_freqs=1,
  field_view_freqs=1,
  field_n_samples=6,
  field_encoder_features=(4,),
  field_encoder_strides=(2,),
)


@pytest.mark.slow  # compiles train steps of its own (10-20 s on 2 cores)
def test_bench_render_times_variants_in_one_process():
  """`bench_render(variants=...)` at a shrunken tiny preset: one row per variant (named), in
  order, each timed with its own overrides: steps_per_call 2 runs 2 steps a call and reports
  seconds per step; a remat variant is the same FLOPs; a variant this code cannot build is an
  error row, not a failure; the JSON records the variants."""
  from kpnerf_jax.bench import bench_render, parse_variants

  variants = parse_variants(
    ["base", "spc2=steps_per_call:2", "remat=field_remat:trunk", "bad=no_such_setting:1"]
  )
  lines = []
  res = bench_render(
    "tiny",
    models=("kpnerf",),
    steps=2,
    repeats=1,
    dtypes=("float32",),
    size=16,
    overrides=_VARIANT_SMALL,
    variants=variants,
    log=lines.append,
  )
  rows = res["rows"]
  assert [r["variant"] for r in rows] == ["base", "spc2", "remat", "bad"]
  base, spc2, remat, bad = rows
  assert "no_such_setting" in bad["error"] and "rays_per_s" not in bad
  assert (base["steps_per_call"], spc2["steps_per_call"], remat["steps_per_call"]) == (1, 2, 1)
  for r in (base, spc2, remat):
    assert r["rays_per_s"] > 0 and r["rays_per_step"] == 2 * 16
  assert remat["field_flops_per_step"] == base["field_flops_per_step"]
  assert res["variants"] == variants
  assert any("spc2" in line and "rays/s" in line for line in lines), lines


@pytest.mark.slow  # three small steps compiled in two subprocesses (about 30 s on 2 cores)
def test_bench_render_against_times_the_baselines_default_beside_each_variant(tmp_path):
  """`bench_render(against=DIR, variants=...)`: the baseline (here a copy of this code) times
  its default alone, without the variants (it may lack their settings); each variant of this
  code is compared with that row."""
  import pathlib
  import shutil

  from kpnerf_jax.bench import bench_render, parse_variants

  src = pathlib.Path(train_lib.__file__).resolve().parents[2]
  shutil.copytree(src, tmp_path / "base" / "src", ignore=shutil.ignore_patterns("__pycache__"))
  res = bench_render(
    "tiny",
    models=("kpnerf",),
    steps=2,
    repeats=1,
    dtypes=("float32",),
    size=16,
    overrides=_VARIANT_SMALL,
    variants=parse_variants(["base", "spc2=steps_per_call:2"]),
    against=str(tmp_path / "base"),
    rounds=1,
    log=lambda _: None,
  )
  (old,) = res["baseline_rows"]
  assert "variant" not in old and old["steps_per_call"] == 1
  assert [(c["variant"], c["old_rays_per_s"]) for c in res["comparison"]] == [
    ("base", old["rays_per_s"]),
    ("spc2", old["rays_per_s"]),
  ]
  assert [r["steps_per_call"] for r in res["rows"]] == [1, 2]


@pytest.mark.slow  # compiles train steps of its own (10-20 s on 2 cores)
def test_bench_variants_writes_each_row_as_it_comes(tmp_path):
  """`bench_variants`: each variant over each sampler in turn, the JSON rewritten after every row
  (a run cut short keeps what it finished), each row with its seconds."""
  from kpnerf_jax.bench import bench_variants

  out, seen = tmp_path / "v.json", []

  def log(line):  # the rows in the file as each variant x sampler is done
    if line.startswith("variant "):
      seen.append(len(json.loads(out.read_text())["rows"]))

  res = bench_variants(
    {"base": {}, "spc2": {"steps_per_call": 2}},
    out,
    preset="tiny",
    dtypes=("float32",),
    samplers=("hierarchical", "proposal"),
    steps=2,
    repeats=1,
    size=16,
    overrides={**_VARIANT_SMALL, "field_n_fine": 4},
    log=log,
  )
  got = [(r["variant"], r["sampler"]) for r in res["rows"]]
  assert got == [
    ("base", "hierarchical"),
    ("base", "proposal"),
    ("spc2", "hierarchical"),
    ("spc2", "proposal"),
  ]
  assert json.loads(out.read_text()) == json.loads(json.dumps(res))
  assert all(r["wall_s"] > 0 and r["rays_per_s"] > 0 for r in res["rows"])
  assert seen == [1, 2, 3, 4]
