"""Training throughput of the paper-size network: env-steps/s of whole PPO updates.

The network is the paper's: 128x128 depth, 65x69x2 spectrogram, SoundSpaces CNNs, FSA fusion,
GRU 512; PPO with 150-step rollouts and 4 epochs. For each number of environments it prints one
JSON line with the median env-steps/s over timed updates, the compile time, the process's peak
memory, and the model-only bound measured in the same run: one batched forward pass over the
rollout's observations plus ``update_epochs`` forward+backward passes, without the environment
and without the rollout's step-by-step recurrence. ``loop_fraction`` is the bound's time over the
update's time.

    python experiments/bench_train.py                    # 5, 16, 64 envs
    python experiments/bench_train.py --envs 5 --steps 150 --repeats 3 --fusion concat
    python experiments/bench_train.py --envs 16 64 --host-devices 2   # data parallel over 2 cores
    python experiments/bench_train.py --envs 5 --scenes builtin       # placeholder audio, text maps
    python experiments/bench_train.py --envs 5 --encoder-chunk 0 50   # encoders in chunks, A/B
    python experiments/bench_train.py --envs 16 --image-size 64 --minibatches 4 --fusion concat \
        --encoder vit-v --vit-size 64 --encoder-chunk 0 50     # Table 3's ViT row at the cpu protocol's sizes
    python experiments/bench_train.py --envs 16 --peer PEER.py --peer-python /path/to/torch/venv/bin/python
    python experiments/bench_train.py --envs 16 --image-size 64 --minibatches 4 --audio render table \
        --num-scenes 2 --max-nodes 24 --repeats 5           # rendered vs precomputed audio, interleaved

``--audio render table`` (issue 14) compiles one update per audio source (the TapBank's per-step
render, and ``--audio table``'s precomputed spectrograms, ``audio/procedural_table.py``) and times
their updates interleaved round-robin in the same process, so that the machine's load falls on both
alike; it prints one ``audio_ab`` line per number of environments with each source's median and
the median of the paired ratios. ``--max-nodes K`` cuts each scene to its first K nodes (breadth
first, ``soundspaces.subscene``): neither the render's nor the lookup's cost per step depends on
the scene's size, the table's build time (N^2 spectrograms) does.

It runs unchanged on a GPU, where the absolute rate is the figure that counts.

Memory: before running a configuration it compiles it and reads XLA's own estimate
(``memory_analysis()``: arguments + outputs + temporaries, less what is aliased) of the update and
of the model-only bound. When that exceeds the budget (``--memory-budget-gb``, default: the
free memory of the device it computes on, the GPU's on a GPU, less 1 GB) it retries with the encoders run in chunks
(``PPOConfig.encoder_chunk``, the same values and gradients, activations recomputed), halving the
chunk until it fits, and says so in the line (``encoder_chunk``, ``notes``); if no chunk
fits, it prints a ``skipped`` line instead of running out of memory. The estimate covers XLA's
buffers of that one program, not the process: at 16 environments it said 3.6 GB for the update
and 3.9 GB for the bound while the process peaked at 8.6 GB resident (docs/benchmarks.md,
session 4), so the budget is compared with what is free when each program is about to run.

The peer (``--peer``): a script that trains the same network elsewhere and prints one JSON line
with ``learner_sps`` (the team's PyTorch transcription of the SoundSpaces AV-Nav learner, run as
``PYTHON PEER.py NUM_ENVS``; it times the learner only, without a simulator or audio). For each
number of environments it runs right after this script's own measurement, in the same invocation,
and the line then carries ``peer_steps_per_s`` and ``ratio_vs_peer``. The peer runs under
``--peer-python`` (default: this interpreter), which must be able to import torch; torch is not a
dependency of this project, so install it in a separate environment. Without ``--peer``, or when
torch is not importable there, the script says so and measures only itself. The peer gets the
caller's environment without the allocator tunables added below (``--peer-malloc-tunables`` gives
it the same ones).

Before jax starts, the allocator tunables and the YNN reduction fix are set
(``experiments/runtime_flags.py``); the first line printed says which flags are in force.
"""

from __future__ import annotations

import argparse
import itertools
import json
import resource
import statistics
import sys
import time

import ctypes
import gc
import os
import subprocess

if __name__ == "__main__":
    from host_devices import apply_host_devices_flag
    from runtime_flags import prepare

    prepare()  # allocator tunables (re-exec) and XLA flags, before jax is imported
    apply_host_devices_flag()  # before jax is imported

import jax

from fsaavn_jax.audio.procedural_table import procedural_host_table
from fsaavn_jax.audio.tap_bank import procedural_tap_bank
from fsaavn_jax.data import load as load_data
from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.machine import cpu_description
from fsaavn_jax.memory import device_memory
from fsaavn_jax.models.encoders import phase_chain_default
from fsaavn_jax.models.policy import ActorCritic, apply_in_chunks
from fsaavn_jax.ppo import PPOConfig, make_train, policy_config_for, shard_runner
from fsaavn_jax.scenes import SceneBank, load_procedural
from fsaavn_jax.data.soundspaces import subscene
from runtime_flags import MALLOC_TUNABLES, describe, peer_env


def peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024 if sys.platform != "darwin" else kb / 2**20


def available_gb() -> float:
    """GB free where the programs compute: the GPU's free memory on a GPU, the machine's
    MemAvailable on a CPU (``memory.device_memory``); inf where neither is known."""
    free = device_memory()[2]
    return float("inf") if free is None else free / 2**30


def compiled_gb(compiled) -> float | None:
    """XLA's memory estimate of a compiled program in GB: arguments + outputs + temporaries, less
    the aliased (donated) bytes; None when the backend gives none."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    total = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
             - m.alias_size_in_bytes)
    return total / 2**30


def smaller_chunk(chunk: int, minibatch: int, smallest: int = 50) -> int | None:
    """The largest encoder chunk at most half of ``chunk`` (0: the whole minibatch) that divides
    the minibatch, or None below ``smallest`` samples (chunks that small cost more time than the
    memory they save is worth here: docs/benchmarks.md, session 3)."""
    c = (chunk or minibatch) // 2
    while c >= smallest and minibatch % c:
        c -= 1
    return c if c >= smallest else None


def torch_importable(python: str) -> str | None:
    """The torch version importable by ``python``, else None."""
    try:
        out = subprocess.run([python, "-c", "import torch; print(torch.__version__)"], capture_output=True,
                             text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def release_memory() -> None:
    """Hand this process's freed heap back to the kernel before a peer runs beside it: the
    allocator tunables keep freed buffers (no trimming), and on a shared 24 GB machine our idle
    heap plus the peer's once got this process OOM-killed. glibc's malloc_trim(0) releases free
    pages regardless of the trim threshold; a no-op elsewhere."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def run_peer(python: str, script: str, num_envs: int, same_tunables: bool) -> dict:
    """Run the peer script for ``num_envs`` and return its JSON line (``learner_sps``...)."""
    release_memory()
    env = peer_env()
    if same_tunables:
        env["GLIBC_TUNABLES"] = MALLOC_TUNABLES
    t0 = time.perf_counter()
    out = subprocess.run([python, script, str(num_envs)], capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"peer {script} failed ({out.returncode}): {out.stderr[-2000:]}")
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    result = json.loads(lines[-1])
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    result["GLIBC_TUNABLES"] = env.get("GLIBC_TUNABLES", "(unset)")
    return result


def peer_fields(args, peer, n: int, peer_results: dict, notes: list, rates: dict) -> dict:
    """The peer's figures for a line of ``n`` envs: ``peer_steps_per_s`` and, for each of this run's
    ``rates`` (name -> env-steps/s), ``ratio_vs_peer[_name]``. The peer runs once per number of
    envs, right after this script's first measurement of it; its failure is reported in the line
    (``peer_error``) rather than losing this script's measurement. {} without a peer."""
    if peer is None:
        return {}
    if n not in peer_results:
        try:
            peer_results[n] = run_peer(args.peer_python, peer, n, args.peer_malloc_tunables)
        except RuntimeError as e:
            peer_results[n] = {"error": str(e)[-500:]}
    result = peer_results[n]
    if "error" in result:
        return {"peer_error": result["error"]}
    if result.get("steps") not in (None, args.steps):
        notes.append(f"the peer's rollouts are {result['steps']} steps, this run's {args.steps}")
    sps = result["learner_sps"]
    return {"peer_steps_per_s": sps,
            **{("ratio_vs_peer" + (f"_{k}" if k else "")): round(r / sps, 3) for k, r in rates.items()},
            "peer": {k: result[k] for k in ("anchor", "torch", "threads", "envs", "rollout_s", "update_s",
                                            "wall_s", "GLIBC_TUNABLES") if k in result}}


def timed(fn, *args, repeats: int):
    out = jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, nargs="+", default=[5, 16, 64], help="numbers of environments")
    ap.add_argument("--steps", type=int, default=150, help="rollout length (paper: 150)")
    ap.add_argument("--repeats", type=int, default=3, help="timed updates; the median is printed")
    ap.add_argument("--fusion", default="fsa", help="fusion (fsa, concat, emul, em, fsa2)")
    ap.add_argument("--modality", default="depth", help="depth, rgb, rgbd, blind")
    ap.add_argument("--encoder", default="cnn", help="encoder set (cnn, vit-v, capsule-v, ...; Table 3)")
    ap.add_argument("--vit-size", type=int, default=224, help="side a ViT encoder resizes to (cpu protocol: 64)")
    ap.add_argument("--capsule-size", type=int, default=128,
                    help="side a capsule encoder resizes to (cpu protocol: 64)")
    ap.add_argument("--image-size", type=int, default=128, help="side of the views")
    ap.add_argument("--hidden", type=int, default=512, help="GRU width")
    ap.add_argument("--host-devices", type=int, default=1, help="CPU devices (cores) to split the envs over")
    ap.add_argument("--scenes", default="procedural", choices=["procedural", "builtin"],
                    help="procedural: the Replica-like train scenes with rendered binaural audio (what training "
                         "uses); builtin: the text maps with placeholder audio (the session-1 figures)")
    ap.add_argument("--num-scenes", type=int, default=None, help="procedural scenes to load (default: all 9)")
    ap.add_argument("--encoder-chunk", type=int, nargs="+", default=[0],
                    help="PPOConfig.encoder_chunk values to compare in the same run (0: encoders in one pass)")
    ap.add_argument("--memory-budget-gb", type=float, default=None,
                    help="largest XLA memory estimate to run (default: available memory less 1 GB)")
    ap.add_argument("--peer", default=None,
                    help="a peer training script printing a JSON line with learner_sps, run as PYTHON PEER NUM_ENVS "
                         "after each measurement (the team's PyTorch AV-Nav anchor); the ratio is printed")
    ap.add_argument("--peer-python", default=sys.executable, help="interpreter for --peer (needs torch)")
    ap.add_argument("--peer-malloc-tunables", action="store_true",
                    help="give the peer the same GLIBC_TUNABLES as this process")
    ap.add_argument("--phase-chain", nargs="+", choices=["on", "off"], default=["on"],
                    help="compare the CNN encoders' phase-major chaining on and off in the same run "
                         "(encoders.phase_chain_default; 'on' is the default code path)")
    ap.add_argument("--precision", nargs="+", choices=["f32", "bf16"], default=["f32"],
                    help="the network's products in f32 or bf16 (PolicyConfig.precision: bf16 operands, f32 "
                         "accumulation); two are measured one after the other in the same run")
    ap.add_argument("--audio", nargs="+", choices=["render", "table"], default=["render"],
                    help="procedural audio sources; two of them are compared in the same run, their updates "
                         "interleaved (render: per-step TapBank render; table: precomputed spectrograms)")
    ap.add_argument("--max-nodes", type=int, default=None,
                    help="cut each procedural scene to its first K nodes (keeps the tables' build short)")
    ap.add_argument("--minibatches", type=int, default=1, help="PPO minibatches per epoch (cpu protocol: 4)")
    ap.add_argument("--table-dtype", default="uint8", choices=["uint8", "float16", "float32"],
                    help="storage of --audio table (cpu protocol: float16)")
    ap.add_argument("--estimate-only", action="store_true",
                    help="compile each configuration and print XLA's memory estimate, without running it")
    args = ap.parse_args()
    if len(args.audio) > 1:  # the audio A/B (bench_audio_ab) times one configuration of the rest
        if len(args.precision) > 1:
            ap.error("--precision: give one value with two --audio sources")
        if args.phase_chain != ["on"] or args.encoder_chunk != [0]:
            ap.error("--phase-chain / --encoder-chunk: the --audio A/B runs the default encoders (on, 0)")
    print(json.dumps(describe()), flush=True)
    peer = None
    if args.peer is None:
        print(json.dumps({"bench": "peer", "note": "no --peer script given: measuring this project only"}), flush=True)
    elif not os.path.exists(args.peer):
        print(json.dumps({"bench": "peer", "note": f"peer script {args.peer} not found: measuring this project only"}),
              flush=True)
    else:
        version = torch_importable(args.peer_python)
        if version is None:
            print(json.dumps({"bench": "peer", "note": f"torch is not importable by {args.peer_python}: "
                              "measuring this project only (pass --peer-python)"}), flush=True)
        else:
            peer = args.peer
            print(json.dumps({"bench": "peer", "script": peer, "python": args.peer_python, "torch": version}),
                  flush=True)

    if args.scenes == "builtin":
        data = load_data("replica", "train", "builtin", image_size=args.image_size)
        bank, audio = data.bank, data.audio
    elif args.audio == ["render"] and args.max_nodes is None:
        data = load_data("replica", "train", "procedural", "telephone", image_size=args.image_size,
                         num_scenes=args.num_scenes)
        bank, audio = data.bank, data.audio
    else:
        scenes = load_procedural("replica", "train", image_size=args.image_size, num_scenes=args.num_scenes)
        if args.max_nodes:
            scenes = [subscene(p, args.max_nodes) for p in scenes]
        bank = SceneBank.stack([p.scene for p in scenes])
        sources = {}
        for kind in args.audio:
            t0 = time.perf_counter()
            sources[kind] = (procedural_tap_bank(scenes, bank, "telephone", "train") if kind == "render" else
                             procedural_host_table(scenes, bank, "telephone", "train", progress=True,
                                                   dtype=args.table_dtype))
            print(json.dumps({"bench": "audio_source", "audio": kind, "scenes": len(scenes),
                              "nodes": [p.scene.num_nodes for p in scenes], "seconds": round(time.perf_counter() - t0, 1),
                              "bytes": sources[kind].nbytes}), flush=True)
        audio = sources[args.audio[0]]
    env = AVNavEnv(bank, EnvConfig(modality=args.modality, reward="soundspaces"))
    params = env.default_params.replace(audio=audio)
    policies = {p: ActorCritic(policy_config_for(env, fusion=args.fusion, encoder=args.encoder, hidden_size=args.hidden,
                                                 precision=p, vit_size=args.vit_size,
                                                 capsule_size=args.capsule_size))
                for p in args.precision}
    if len(args.audio) > 1:
        policy = policies[args.precision[0]]
        peer_results = {}
        for n in args.envs:
            line = bench_audio_ab(args, env, {k: params.replace(audio=a) for k, a in sources.items()}, policy, n)
            notes = []
            line.update(peer_fields(args, peer, n, peer_results, notes,
                                    {k: line[f"{k}_env_steps_per_s"] for k in sources}))
            if notes:
                line["notes"] = notes
            print(json.dumps(line), flush=True)
        return
    peer_results = {}
    for n, chunk0, chain, prec in itertools.product(args.envs, args.encoder_chunk, args.phase_chain, args.precision):
        if jax.device_count() > 1 and n % jax.device_count():
            continue
        with phase_chain_default(chain == "on"):  # the encoders are traced inside
            line = bench_one(args, env, params, policies[prec], n, chunk0, chain, peer, peer_results)
        print(json.dumps(line), flush=True)


def bench_audio_ab(args, env, params_by_audio, policy, n):
    """The ``audio_ab`` line: one compiled update per audio source, timed interleaved (module docstring)."""
    programs = {}
    for kind, params in params_by_audio.items():
        ppo = PPOConfig(num_envs=n, num_steps=args.steps, num_updates=1000, num_minibatches=args.minibatches)
        trainer = make_train(ppo, env, params, policy)
        runner = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        compiled = trainer.chunk.lower(runner, 1).compile()
        compile_s = time.perf_counter() - t0
        runner, _ = jax.block_until_ready(compiled(runner))  # a first update, untimed
        programs[kind] = [compiled, runner, compile_s, []]
    for _ in range(args.repeats):
        for kind, prog in programs.items():
            t0 = time.perf_counter()
            prog[1], _ = jax.block_until_ready(prog[0](prog[1]))
            prog[3].append(time.perf_counter() - t0)
    steps = n * args.steps
    kinds = list(programs)
    base, other = programs[kinds[0]][3], programs[kinds[1]][3]
    return {
        "bench": "audio_ab", "num_envs": n, "rollout_steps": args.steps, "minibatches": args.minibatches,
        "image_size": args.image_size, "hidden": args.hidden, "fusion": args.fusion, "policy": policy.config.name,
        "repeats": args.repeats,
        **{f"{k}_env_steps_per_s": round(steps / statistics.median(p[3]), 1) for k, p in programs.items()},
        **{f"{k}_update_s": [round(t, 2) for t in p[3]] for k, p in programs.items()},
        **{f"{k}_compile_s": round(p[2], 1) for k, p in programs.items()},
        f"speedup_{kinds[1]}_over_{kinds[0]}_median_paired": round(statistics.median(
            b / o for b, o in zip(base, other)), 3),
        "load_average": os.getloadavg(), "peak_rss_mb": round(peak_rss_mb()), "backend": jax.default_backend(),
        "cpu": cpu_description(), "jax": jax.__version__,
    }


def bench_one(args, env, params, policy, n, chunk, chain, peer, peer_results):
    """One configuration's JSON line (see the module docstring)."""
    budget = args.memory_budget_gb if args.memory_budget_gb is not None else available_gb() - 1.0
    notes = []
    while True:
        ppo = PPOConfig(num_envs=n, num_steps=args.steps, num_updates=1000, encoder_chunk=chunk,
                        num_minibatches=args.minibatches)
        trainer = make_train(ppo, env, params, policy)
        runner = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        if jax.device_count() > 1:
            runner = shard_runner(runner)
        t0 = time.perf_counter()
        compiled = trainer.chunk.lower(runner, 1).compile()
        compile_s = time.perf_counter() - t0
        est = compiled_gb(compiled)
        if est is None or est <= budget:
            break
        notes.append(f"encoder_chunk={chunk}: XLA estimate {est:.1f} GB > budget {budget:.1f} GB")
        chunk = smaller_chunk(chunk, n // args.minibatches * args.steps)  # chunks split one minibatch
        if chunk is None:
            break
        del compiled, runner, trainer
    if est is not None and est > budget:
        return {"bench": "train", "num_envs": n, "phase_chain": chain, "skipped": True, "notes": "; ".join(notes),
                "estimate_gb": round(est, 1), "budget_gb": round(budget, 1)}
    if args.estimate_only:
        return {"bench": "train", "num_envs": n, "phase_chain": chain, "estimate_only": True, "encoder_chunk": chunk,
                "estimate_gb": round(est, 2) if est is not None else None, "budget_gb": round(budget, 1),
                "compile_s": round(compile_s, 1), **({"notes": "; ".join(notes)} if notes else {})}
    update_s, (runner, _) = timed(compiled, runner, repeats=args.repeats)
    del compiled

    # The model-only bound on the same data: a batched forward over the rollout plus the
    # epochs' forward+backward passes (the encoders chunked as the loss runs them).
    *_, traj = jax.jit(trainer.rollout)(runner)
    p = runner.train_state.params
    h0 = runner.hidden

    def apply(p, h0, traj, chunk=chunk):
        if chunk:
            return apply_in_chunks(policy, {"params": p}, h0, (traj.obs, traj.first), chunk)
        return policy.apply({"params": p}, h0, (traj.obs, traj.first))

    def loss(p, h0, traj):
        _, logits, value = apply(p, h0, traj, chunk)
        return jax.nn.log_softmax(logits).mean() + value.mean()

    # The rollout is an argument, not a closure: captured arrays would become constants.
    @jax.jit
    def model_only(p, h0, traj):
        fwd = apply(p, h0, traj)[2].sum()

        # Each epoch's gradient feeds the next epoch's parameters, as in training, so that XLA
        # cannot merge the identical passes into one.
        def epoch(p, _):
            g = jax.grad(loss)(p, h0, traj)
            return jax.tree_util.tree_map(lambda a, b: a - 1e-6 * b, p, g), None

        p, _ = jax.lax.scan(epoch, p, None, length=ppo.update_epochs)
        return fwd + jax.tree_util.tree_leaves(p)[0].sum()

    bound_compiled = model_only.lower(p, h0, traj).compile()
    bound_est = compiled_gb(bound_compiled)
    if args.memory_budget_gb is None:  # what is free now, with the update's buffers still held
        budget = available_gb() - 1.0
    if bound_est is not None and bound_est > budget:
        bound_s = None
        notes.append(f"model bound not run: XLA estimate {bound_est:.1f} GB > budget {budget:.1f} GB")
    else:
        bound_s, _ = timed(bound_compiled, p, h0, traj, repeats=args.repeats)
    del bound_compiled, traj, runner, p, h0
    steps = n * args.steps
    rate = steps / update_s
    peer_line = peer_fields(args, peer, n, peer_results, notes, {"": rate})
    return {
        "bench": "train",
        "num_envs": n,
        "rollout_steps": args.steps,
        "fusion": args.fusion,
        "policy": policy.config.name,
        "modality": args.modality,
        "image_size": args.image_size,
        "hidden": args.hidden,
        "scenes": args.scenes,
        "encoder_chunk": chunk,
        "phase_chain": chain,
        "env_steps_per_s": round(rate, 1),
        "update_s": round(update_s, 2),
        "model_bound_steps_per_s": round(steps / bound_s, 1) if bound_s else None,
        "loop_fraction": round(bound_s / update_s, 3) if bound_s else None,
        **peer_line,
        "compile_s": round(compile_s, 1),
        "estimate_gb": round(est, 2) if est is not None else None,
        "bound_estimate_gb": round(bound_est, 2) if bound_est is not None else None,
        **({"notes": "; ".join(notes)} if notes else {}),
        "peak_rss_mb": round(peak_rss_mb()),
        "conv_impl": policy.config.conv_impl,
        "precision": policy.config.precision,
        "backend": jax.default_backend(),
        "devices": jax.device_count(),
        "cpu": cpu_description(),
        "jax": jax.__version__,
    }


if __name__ == "__main__":
    main()
