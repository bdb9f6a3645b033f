"""Engine benchmark: prints tables and writes JSON (benchmarks/results/engine.json by default).

Measured in one run, medians of repeated calls, random weights in bf16 (fp32 where the CPU has
no bf16 support):
- plan latency at batch 1 for rounds 1, 2, 3, 5, 10 with and without the context cache;
- token editing (replace_confidence, 3 rounds) against autoregressive decoding with and without
  a KV cache;
- throughput (plans/s) at batch 1, 8, 32;
- achieved TFLOP/s of the model's matmuls against the bf16 matmul peak measured in the same run;
- ``--paper``: paper-1b at batch 1 (cached vs uncached 3-round plans), its backbone's prefill
  against Hugging Face transformers' ``Qwen3Model`` at the same shapes and context length, timed in turn
  (``pip install -e '.[bench]'``), and the memory of saving then loading a paper-1b checkpoint;
- peak RSS of loading and planning with ``tiny`` (each memory figure in a fresh process).

Editing rounds: with random weights no token is ever confident, so ``replace_confidence`` would
stop after round 2. Latency rows therefore use ``full_replace`` (every round runs) and the
editing-vs-AR row uses ``replace_confidence`` with threshold 0 (every token accepted, every round
runs); the cost of a round does not depend on what it accepts.

    python benchmarks/engine.py [--paper] [--repeats N] [--out PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import write_results  # noqa: E402
from model_core import ModelConfig, PlanOptions, Scene, WorldActionModel, build_model  # noqa: E402
from model_core.autoregressive import plan_autoregressive  # noqa: E402
from model_core.checkpoint import read_config  # noqa: E402
from model_core.layouts import policy_layout  # noqa: E402
from model_core.runtime import resolve_dtype  # noqa: E402


def median_time(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def matmul_peak(dtype: torch.dtype, n: int = 4096, repeats: int = 5) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    t = median_time(lambda: a @ b, repeats)
    return 2 * n**3 / t / 1e12


def backbone_flops_per_token(cfg: ModelConfig, keys: int) -> float:
    """Matmul FLOPs of one token through the backbone attending to ``keys`` keys."""
    hd = cfg.head_dim
    proj = cfg.d_model * (cfg.n_heads + 2 * cfg.n_kv_heads) * hd + cfg.n_heads * hd * cfg.d_model
    mlp = 3 * cfg.d_model * cfg.ffn_dim
    attn = 2 * cfg.n_heads * hd * keys
    return 2 * cfg.n_layers * (proj + mlp) + 2 * cfg.n_layers * attn


def plan_flops(cfg: ModelConfig, rounds: int, batch: int) -> float:
    L = policy_layout(cfg)
    ctx = L.end_of("decision_query")
    prefill = sum(backbone_flops_per_token(cfg, k / 2) for k in [ctx]) * ctx  # causal: half the keys on average
    decision = backbone_flops_per_token(cfg, ctx + 1) + 2 * cfg.d_model * cfg.n_decisions
    per_round = cfg.n_action_tokens * (backbone_flops_per_token(cfg, L.length) + 2 * cfg.d_model * cfg.action_vocab)
    return batch * (prefill + decision + rounds * per_round)


def scenes(cfg: ModelConfig, n: int, seed: int = 0) -> list[Scene]:
    rng = np.random.default_rng(seed)
    return [
        Scene(
            velocity=(10.0, 0.0),
            acceleration=(0.2, 0.0),
            command="straight",
            frame_tokens=rng.integers(0, cfg.codebook_size, (cfg.n_context_frames, cfg.tokens_per_frame)),
        )
        for _ in range(n)
    ]


def bench_preset(name: str, dtype: torch.dtype, repeats: int, batches=(1, 8, 32), full: bool = True) -> dict:
    cfg = ModelConfig.from_name(name)
    eng = WorldActionModel(build_model(cfg, dtype=dtype))
    one = scenes(cfg, 1)
    out: dict = {"preset": name, "latency_ms": {}, "editing_vs_ar_ms": {}, "throughput": {}}
    rounds_list = (1, 2, 3, 5, 10) if full else (3,)
    for r in rounds_list:
        opt = PlanOptions(rounds=r, scheduler="full_replace")
        row = {}
        for cached in (True, False):
            row["cached" if cached else "uncached"] = 1e3 * median_time(
                lambda c=cached, o=opt: eng.plan(one, o, c), repeats
            )
        row["speedup"] = row["uncached"] / row["cached"]
        out["latency_ms"][r] = row
    editing = PlanOptions(rounds=3, scheduler="replace_confidence", scheduler_params={"threshold": 0.0})
    ed = 1e3 * median_time(lambda: eng.plan(one, editing), repeats)
    ar_cache = 1e3 * median_time(lambda: plan_autoregressive(eng, one, True), repeats)
    ar_nocache = 1e3 * median_time(lambda: plan_autoregressive(eng, one, False), max(1, repeats // 2))
    out["editing_vs_ar_ms"] = {
        "editing_r3": ed,
        "ar_kv_cache": ar_cache,
        "ar_no_cache": ar_nocache,
        "speedup_vs_ar_cache": ar_cache / ed,
        "speedup_vs_ar_no_cache": ar_nocache / ed,
    }
    opt3 = PlanOptions(rounds=3, scheduler="full_replace")
    for b in batches:
        batch = scenes(cfg, b, seed=b)
        t = median_time(lambda bb=batch: eng.plan(bb, opt3), repeats if b < 32 else max(2, repeats // 2))
        out["throughput"][b] = {"seconds": t, "plans_per_s": b / t, "tflops": plan_flops(cfg, 3, b) / t / 1e12}
    if 1 in out["throughput"] and 32 in out["throughput"]:
        out["batch32_over_batch1"] = out["throughput"][32]["plans_per_s"] / out["throughput"][1]["plans_per_s"]
    return out


DEFAULT_CHECKPOINT = ROOT / "checkpoints" / "default"
SCENE_CARS = (2, 8)  # cars in view for the scene term's rows (a validation state holds 1.8 on average)


def with_cars(head, k: int, seed: int = 0):
    """The scene head's reading with exactly ``k`` cells above the car threshold (random cells, each
    car near the ego's lane at the ego's speed plus up to 3 m/s): the term's cost depends on how
    many cars it judges, and random weights would find a car in half of the cells."""
    read = head.read

    def reading(frame, speed):
        r = read(frame, speed)
        g = torch.Generator().manual_seed(seed)
        B, gh, gw = r.car_logit.shape
        logit = torch.full_like(r.car_logit, -10.0)
        for b in range(B):
            cells = torch.randperm(gh * gw, generator=g)[:k]
            logit[b].view(-1)[cells] = 10.0
        r.car_logit = logit
        r.car_velocity = r.car_velocity.clamp(-3.0, 3.0)
        r.car_velocity[..., 0] += speed[:, None, None].to(r.car_velocity.dtype)
        r.road_logit = r.road_logit.abs()  # road everywhere: every decision judged to the end
        return r

    head.read = reading
    return head


def bench_decision_heads(dtype: torch.dtype, repeats: int, tube: float = 0.3) -> dict:
    """A 3-round plan at batch 1 and 8: the paper's (no tube), with a decision tube
    (``decision_tube_mps2``), with the tube and the decision head's path term
    (``decision_path_head``), and with both terms and the scene term (``decision_scene_head``)
    judging ``SCENE_CARS`` cars in view (``with_cars``), the same weights otherwise, timed in turn
    (ABC ABC ...) so that drift falls on all."""
    cfg = ModelConfig.from_name("tiny")
    path = dataclasses.replace(cfg, decision_tube_mps2=tube, decision_path_head=True)
    variants = {"no_tube_ms": cfg, "tube_ms": dataclasses.replace(cfg, decision_tube_mps2=tube), "tube_path_ms": path}
    layers = read_config(DEFAULT_CHECKPOINT)[0].scene_head_layers  # the default's scene head
    scene = dataclasses.replace(path, decision_scene_head=True, scene_head_layers=layers)
    variants |= {f"scene_{k}_cars_ms": scene for k in SCENE_CARS}
    engines = {k: WorldActionModel(build_model(c, dtype=dtype)) for k, c in variants.items()}
    for k in SCENE_CARS:
        with_cars(engines[f"scene_{k}_cars_ms"].model.scene_head, k)
    opt = PlanOptions(rounds=3, scheduler="full_replace")
    out: dict = {"tube_mps2": tube, "scene_head_layers": layers}
    for b in (1, 8):
        batch = scenes(cfg, b, seed=b)
        times: dict[str, list[float]] = {k: [] for k in engines}
        for _ in range(repeats):
            for key, eng in engines.items():
                times[key].append(1e3 * median_time(lambda e=eng, bb=batch: e.plan(bb, opt), 1))
        row = {k: float(np.median(v)) for k, v in times.items()}
        base = row["no_tube_ms"]
        out[b] = {**row, "ratio": row["tube_ms"] / base, "path_ratio": row["tube_path_ms"] / base}
        out[b] |= {f"scene_{k}_cars_ratio": row[f"scene_{k}_cars_ms"] / row["tube_path_ms"] for k in SCENE_CARS}
    return out


def hf_qwen3(cfg: ModelConfig):
    """Hugging Face transformers' ``Qwen3Model`` at our backbone's shapes, bf16; None without it."""
    try:
        from transformers import Qwen3Config, Qwen3Model
    except ImportError:
        return None
    hf_cfg = Qwen3Config(
        vocab_size=cfg.codebook_size,
        hidden_size=cfg.d_model,
        intermediate_size=cfg.ffn_dim,
        num_hidden_layers=cfg.n_layers,
        num_attention_heads=cfg.n_heads,
        num_key_value_heads=cfg.n_kv_heads,
        head_dim=cfg.head_dim,
        max_position_embeddings=4096,
        rope_parameters={"rope_type": "default", "rope_theta": cfg.rope_theta},
    )
    torch.set_default_dtype(torch.bfloat16)
    try:
        return Qwen3Model(hf_cfg).eval()
    finally:
        torch.set_default_dtype(torch.float32)


def bench_prefill(eng: WorldActionModel, tokens: int, repeats: int) -> dict:
    """Our backbone's causal prefill of ``tokens`` against ``Qwen3Model``'s at the same shapes, the
    two timed in turn (ours, theirs, ours, ...) so that the machine's drift falls on both."""
    cfg = eng.cfg
    x = torch.randn(1, tokens, cfg.d_model, dtype=eng.dtype)
    pos = torch.arange(tokens)[None].expand(3, -1)
    mask = torch.ones(tokens, tokens, dtype=torch.bool).tril()
    flops = backbone_flops_per_token(cfg, tokens / 2) * tokens
    fns = {"ours": lambda: eng.model.hidden(x, pos, mask)}
    hf = hf_qwen3(cfg)
    if hf is not None:
        ids = torch.randint(0, cfg.codebook_size, (1, tokens))
        fns["hf_qwen3"] = lambda: hf(input_ids=ids, use_cache=False)
    times: dict[str, list[float]] = {k: [] for k in fns}
    with torch.inference_mode():
        for fn in fns.values():
            fn()
        for _ in range(repeats):
            for k, fn in fns.items():
                t = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t)
    out = {}
    for k, ts in times.items():
        t = float(np.median(ts))
        out[k] = {"seconds": t, "tflops": flops / t / 1e12, "tokens": tokens, "all_seconds": ts}
    if hf is None:
        out["hf_qwen3"] = {"skipped": "transformers is not installed (pip install -e '.[bench]')"}
    else:
        out["hf_over_ours"] = out["hf_qwen3"]["seconds"] / out["ours"]["seconds"]
    return out


MEMORY_SCRIPT = r"""
import json, sys, time, torch
sys.path.insert(0, {root!r})
def hwm_mib():
    # VmHWM, not ru_maxrss: Linux keeps ru_maxrss across exec, so a child of a big parent would
    # report the parent's peak
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
from model_core import ModelConfig, build_model, save_checkpoint, load_checkpoint, PlanOptions
from benchmarks.engine import scenes
mode, path = sys.argv[1], sys.argv[2]
out = {{}}
if mode == "save":
    m = build_model(ModelConfig.from_name(sys.argv[3]), dtype=torch.bfloat16)
    t = time.perf_counter(); save_checkpoint(m, path, dtype=torch.bfloat16); out["save_s"] = time.perf_counter() - t
else:
    t = time.perf_counter(); eng = load_checkpoint(path, dtype="bf16"); out["load_s"] = time.perf_counter() - t
    out["rss_after_load_mib"] = hwm_mib()
    # planning touches every weight of the backbone and heads, so the peak counts them all
    for batch in (1, 8)[: int(sys.argv[3])]:
        eng.plan(scenes(eng.cfg, batch), PlanOptions(rounds=3))
out["peak_rss_mib"] = hwm_mib()
print(json.dumps(out))
"""


def memory_run(*args: str) -> dict:
    code = MEMORY_SCRIPT.format(root=str(ROOT))
    res = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def bench_memory(preset: str, tmp: Path, plan: bool) -> dict:
    path = tmp / preset
    saved = memory_run("save", str(path), preset)
    loaded = memory_run("load", str(path), "2" if plan else "1")
    size = sum(f.stat().st_size for f in path.iterdir())
    return {"checkpoint_mib": size / 2**20, "save": saved, "load": loaded}


def print_table(title: str, header: list[str], rows: list[list]) -> None:
    print(f"\n{title}")
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    print("  ".join(str(h).ljust(w) for h, w in zip(header, widths, strict=True)))
    for r in rows:
        print("  ".join(str(x).ljust(w) for x, w in zip(r, widths, strict=True)))


def print_heads(heads: dict) -> None:
    scene_keys = [f"scene_{k}_cars" for k in SCENE_CARS]
    print_table(
        f"tiny: 3-round plan without and with the decision tube ({heads['tube_mps2']} m/s^2), with the tube"
        " and the head's path term, and with the scene term as well (cars in view), ms",
        ["batch", "no tube", "tube", "tube + path term", *(f"+ scene, {k} cars" for k in SCENE_CARS), "ratios"],
        [
            [b, *(f"{heads[b][k]:.1f}" for k in ("no_tube_ms", "tube_ms", "tube_path_ms")),
             *(f"{heads[b][k + '_ms']:.1f}" for k in scene_keys),
             f"{heads[b]['ratio']:.2f}, {heads[b]['path_ratio']:.2f}; scene / path "
             + ", ".join(f"{heads[b][k + '_ratio']:.2f}" for k in scene_keys)]
            for b in (1, 8)
        ],
    )  # fmt: skip


def _cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), or the machine's architecture."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paper", action="store_true", help="also benchmark paper-1b (minutes, ~8 GB of RAM)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--dtype", default="auto")
    ap.add_argument("--out", default=None, help="default: benchmarks/results/engine.json (--heads: engine-heads.json)")
    ap.add_argument("--heads", action="store_true", help="only the decision heads' table (minutes where bf16 is slow)")
    args = ap.parse_args()
    dtype = resolve_dtype(args.dtype, torch.device("cpu"))
    out = args.out or str(ROOT / "benchmarks" / "results" / ("engine-heads.json" if args.heads else "engine.json"))
    result: dict = {
        "hardware": {
            "cpu": _cpu_name(),
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
        "dtype": str(dtype).replace("torch.", ""),
    }
    if args.heads:
        result["tiny_decision_heads"] = heads = bench_decision_heads(dtype, args.repeats)
        print_heads(heads)
        write_results(out, result)
        return
    result["matmul_peak_tflops"] = {"bf16": matmul_peak(torch.bfloat16), "fp32": matmul_peak(torch.float32)}
    print(
        f"matmul peak (4096^3): bf16 {result['matmul_peak_tflops']['bf16']:.2f} TFLOP/s, "
        f"fp32 {result['matmul_peak_tflops']['fp32']:.2f} TFLOP/s; {result['hardware']}"
    )
    tiny = bench_preset("tiny", dtype, args.repeats)
    result["tiny"] = tiny
    result["tiny_decision_heads"] = heads = bench_decision_heads(dtype, args.repeats)
    print_heads(heads)
    with tempfile.TemporaryDirectory() as tmp:
        result["tiny"]["memory"] = bench_memory("tiny", Path(tmp), plan=True)
        if args.paper:
            cfg = ModelConfig.from_name("paper-1b")
            eng = WorldActionModel(build_model(cfg, dtype=dtype))
            one = scenes(cfg, 1)
            pr = {}
            for cached in (True, False):
                opt = PlanOptions(rounds=3, scheduler="full_replace")
                pr["cached" if cached else "uncached"] = 1e3 * median_time(
                    lambda c=cached, o=opt: eng.plan(one, o, c), 2
                )
            pr["speedup"] = pr["uncached"] / pr["cached"]
            ctx_len = policy_layout(cfg).end_of("decision_query")
            prefill = bench_prefill(eng, ctx_len, 5)
            paper = {"plan_r3_ms": pr, "prefill_ours": prefill["ours"], "prefill_hf_qwen3": prefill["hf_qwen3"]}
            paper["prefill_hf_over_ours"] = prefill.get("hf_over_ours")
            del eng
            paper["memory"] = bench_memory("paper-1b", Path(tmp), plan=False)  # plans at batch 1 only
            result["paper-1b"] = paper
    peak = result["matmul_peak_tflops"]["bf16" if dtype == torch.bfloat16 else "fp32"]
    print_table(
        "tiny: plan latency at batch 1 (ms)",
        ["rounds", "cached", "uncached", "uncached/cached"],
        [
            [r, f"{v['cached']:.1f}", f"{v['uncached']:.1f}", f"{v['speedup']:.2f}x"]
            for r, v in tiny["latency_ms"].items()
        ],
    )
    e = tiny["editing_vs_ar_ms"]
    print_table(
        "tiny: token editing vs autoregressive decoding, batch 1 (ms)",
        ["editing R3", "AR + KV cache", "AR no cache", "vs AR cache", "vs AR no cache"],
        [
            [
                f"{e['editing_r3']:.1f}",
                f"{e['ar_kv_cache']:.1f}",
                f"{e['ar_no_cache']:.1f}",
                f"{e['speedup_vs_ar_cache']:.1f}x",
                f"{e['speedup_vs_ar_no_cache']:.1f}x",
            ]
        ],
    )
    print_table(
        "tiny: throughput, 3 rounds",
        ["batch", "plans/s", "TFLOP/s", "of bf16 peak"],
        [
            [b, f"{v['plans_per_s']:.1f}", f"{v['tflops']:.3f}", f"{100 * v['tflops'] / peak:.1f}%"]
            for b, v in tiny["throughput"].items()
        ],
    )
    print(f"batch 32 / batch 1 plans/s: {tiny.get('batch32_over_batch1', float('nan')):.2f}x")
    m = tiny["memory"]
    print(
        f"tiny memory: checkpoint {m['checkpoint_mib']:.1f} MiB, load {m['load']['load_s']:.2f} s, "
        f"peak RSS loading+planning {m['load']['peak_rss_mib']:.0f} MiB"
    )
    if "paper-1b" in result:
        p = result["paper-1b"]
        print_table(
            "paper-1b, batch 1",
            ["what", "value"],
            [
                ["plan R3 cached (s)", f"{p['plan_r3_ms']['cached'] / 1e3:.2f}"],
                ["plan R3 uncached (s)", f"{p['plan_r3_ms']['uncached'] / 1e3:.2f}"],
                ["uncached / cached", f"{p['plan_r3_ms']['speedup']:.2f}x"],
                [
                    f"our prefill of {p['prefill_ours']['tokens']} tokens (s)",
                    f"{p['prefill_ours']['seconds']:.2f} ({p['prefill_ours']['tflops']:.2f} TFLOP/s)",
                ],
                [
                    "HF Qwen3Model prefill, same shapes (s)",
                    p["prefill_hf_qwen3"].get("skipped")
                    or f"{p['prefill_hf_qwen3']['seconds']:.2f} ({p['prefill_hf_qwen3']['tflops']:.2f} TFLOP/s)",
                ],
                ["theirs / ours (timed in turn)", f"{p['prefill_hf_over_ours'] or float('nan'):.2f}x"],
                ["checkpoint (MiB)", f"{p['memory']['checkpoint_mib']:.0f}"],
                [
                    "save (s) / its peak RSS (MiB)",
                    f"{p['memory']['save']['save_s']:.1f} / {p['memory']['save']['peak_rss_mib']:.0f}",
                ],
                [
                    "load (s) / peak RSS with a plan (MiB)",
                    f"{p['memory']['load']['load_s']:.2f} / {p['memory']['load']['peak_rss_mib']:.0f}",
                ],
            ],
        )
    write_results(out, result)


if __name__ == "__main__":
    main()
