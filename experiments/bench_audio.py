"""Cost and memory of the environment's rendered audio (``audio.tap_bank.TapBank``).

For each family it prints JSON lines with
- ``rt60``: the Eyring T60 of the training scenes' rooms (median, 10th/90th percentiles);
- ``machine``: the flags, host, CPU, load average and jax version of the run;
- ``render``: median ms per spectrogram observation, rendered for random (scene, receiver,
  heading, source, sound) in vmapped batches: the render as the env runs it (``TapBank.spectrogram``,
  ``render_chunk`` observations at a time) against the path before chunking (``render_chunk=0``:
  one vmapped program over the whole batch) and the placeholder spectrogram, timed interleaved in
  the same run (this VM is often shared: only same-run ratios mean much), and the largest
  difference between the two renders;
- ``truncated`` (with ``--truncated-fft``): the approximation of ``TapBank.fft_len``, shorter FFTs
  with the RIR cut to fit: its ms per observation against the exact render, interleaved, and its
  largest error against it, with the T60 of the worst observation's room;
- ``env``: env-steps/s of the blind env (vmapped, observations read in full) with rendered audio,
  chunked and unchunked, against the same env with placeholder audio, in the same run, one after
  the other (``bench_env.bench_jax``);
- ``memory``: resident bytes of the audio per split and sound split, per scene slot, and what
  exact float16 spectrogram tables of one sound would take for the same slots (arithmetic).

    python experiments/bench_audio.py                      # both families
    python experiments/bench_audio.py --family replica --batch 16 64
    python experiments/bench_audio.py --family replica --batch 16 --parts render --repeats 41
    python experiments/bench_audio.py --family replica --batch 16 --parts render --truncated-fft 61440 73728
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench_env import bench_jax
from fsaavn_jax.audio.acoustics import room_tails
from fsaavn_jax.audio.placeholder import placeholder_spectrogram
from fsaavn_jax.audio.spectrogram import num_stft_frames, spectrogram_shape
from fsaavn_jax.audio.tap_bank import resolve_render_chunk
from fsaavn_jax.data import load as load_data
from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.machine import cpu_description
from fsaavn_jax.scenes.sets import SAMPLE_RATE, load_procedural


def median_ms(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def interleaved_ms(fns, args, repeats):
    """{name: (median wall ms, min wall ms, median CPU ms)} per call of each of ``fns`` (same args),
    the calls interleaved round-robin so that a shared machine's load falls on all of them alike,
    and "paired_ratio": the median over rounds of (second's wall time / first's).

    CPU ms is the process's CPU time (all its threads) during the call: on an oversubscribed VM
    the wall time also counts the time other processes held the cores, the CPU time does not."""
    for fn in fns.values():
        jax.block_until_ready(fn(*args))
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn(*args))
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    out = {k: (1e3 * statistics.median(wall[k]), 1e3 * min(wall[k]), 1e3 * statistics.median(cpu[k])) for k in fns}
    first, second = list(fns)[:2]
    out["paired_ratio"] = statistics.median(b / a for a, b in zip(wall[first], wall[second]))
    return out


def random_draws(bank, taps, batch, seed):
    """i32[batch] x 5: random (scene, receiver, heading, source, sound) over the real nodes."""
    ks, kr, kh, kt, kn = jax.random.split(jax.random.PRNGKey(seed), 5)
    s = jax.random.randint(ks, (batch,), 0, int(bank.scene_mask.sum()))
    n = bank.num_nodes[s]
    r = jax.random.randint(kr, (batch,), 0, n)
    t = jax.random.randint(kt, (batch,), 0, n)
    h = jax.random.randint(kh, (batch,), 0, 4)
    snd = jax.random.randint(kn, (batch,), 0, taps.num_sounds)
    return s, r, h, t, snd


def bench_render(bank, taps, batch, repeats):
    """(median ms per observation of the env's render, of the placeholder) (``experiments/roofline.py``)."""
    ms, _ = bench_render_ab(bank, taps, batch, repeats, taps.chunk_size)
    return ms["chunked"][0], ms["placeholder"][0]


def bench_render_ab(bank, taps, batch, repeats, chunk):
    """Per observation: (median, min) ms of the chunked render, of the unchunked one (the path
    before chunking) and of the placeholder, interleaved; and their largest difference."""
    s, r, h, t, snd = random_draws(bank, taps, batch, batch)
    frames = spectrogram_shape(taps.num_samples)[1]
    new = jax.jit(jax.vmap(taps.replace(render_chunk=chunk).spectrogram))
    old = jax.jit(jax.vmap(taps.replace(render_chunk=0).spectrogram))
    placeholder = jax.jit(jax.vmap(lambda s, r, h, t, _: placeholder_spectrogram(bank.binaural_gain[s, r, h, t], frames)))
    args = (s, r, h, t, snd)
    diff = float(np.abs(np.asarray(new(*args)) - np.asarray(old(*args))).max())
    fns = {"chunked": new, "unchunked": old, "placeholder": placeholder}
    # The FFTs alone, on random arrays of the render's shapes, interleaved with the renders.
    rng = np.random.default_rng(0)
    frames = num_stft_frames(taps.num_samples)
    floor_args = (jnp.asarray(rng.standard_normal((batch, 2, taps.num_samples)), jnp.float32),
                  taps.clip_spectra[snd], jnp.asarray(rng.standard_normal((batch, 2, frames, 400)), jnp.float32))
    floor = fft_floor(taps, max(1, chunk))
    fns["fft_floor"] = lambda *_: floor(*floor_args)
    ms = interleaved_ms(fns, args, repeats)
    paired = ms.pop("paired_ratio")
    return {k: tuple(x / batch for x in v) for k, v in ms.items()} | {"paired_ratio": (paired,)}, diff


def fft_floor(taps, chunk):
    """The FFTs of the exact render and nothing else, batched as the chunked render is: per
    observation an rfft of the binaural RIR f32[2,T] and an irfft of its product with a clip
    spectrum, both of ``fft_size`` points, and the STFT's rfft of 2 x F frames of 400 samples at
    512 points. Arguments (h f32[B,2,T], X c64[B,L//2+1], frames f32[B,2,F,400])."""
    T, L = taps.num_samples, taps.fft_size

    def one(h, x, frames):
        # Reduced to one number each, so that writing the outputs back costs nothing.
        y = jnp.fft.irfft(x[None] * jnp.fft.rfft(h, n=L), n=L)[:, :T]
        return jnp.abs(y).sum() + jnp.abs(jnp.fft.rfft(frames, n=512)).sum()

    return jax.jit(lambda h, x, f: jax.lax.map(lambda a: one(*a), (h, x, f), batch_size=chunk))


def bench_truncated(bank, taps, approx, batch, repeats):
    """The shorter-FFT approximation ``approx`` (a TapBank with ``fft_len``) against the exact
    ``taps``: (median, min) ms per observation of both, interleaved, and the approximation's
    largest error with the T60 of that observation's room."""
    s, r, h, t, snd = random_draws(bank, taps, batch, 7 * batch)
    exact, short = jax.jit(jax.vmap(taps.spectrogram)), jax.jit(jax.vmap(approx.spectrogram))
    args = (s, r, h, t, snd)
    want, got = np.asarray(exact(*args)), np.asarray(short(*args))
    err = np.abs(got - want).max(axis=(1, 2, 3))
    tol = 1e-4 * np.maximum(1.0, want.max(axis=(1, 2, 3)))  # the bound of tests/test_tap_bank.py
    rt60 = np.asarray(taps.room_rt60[s, taps.node_room[s, r]])
    ms = interleaved_ms({"truncated": short, "exact": exact}, args, repeats)
    paired = ms.pop("paired_ratio")
    ms = {k: tuple(x / batch for x in v) for k, v in ms.items()} | {"paired_ratio": (paired,)}
    return (ms, float(err.max()), float(rt60[err.argmax()]),
            float((err < tol).mean()))


def machine(args):
    return {"bench": "machine", "argv": sys.argv[1:], "flags": vars(args), "host": platform.node(),
            "cpu": cpu_description(),
            "cores": os.cpu_count(), "loadavg": [round(x, 2) for x in os.getloadavg()], "jax": jax.__version__,
            "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--family", nargs="+", default=["replica", "mp3d"], choices=["replica", "mp3d"])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 16, 64], help="observations rendered per call")
    ap.add_argument("--envs", type=int, default=16, help="environments in the env benchmark")
    ap.add_argument("--steps", type=int, default=20, help="steps per compiled call in the env benchmark")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats; the median is printed")
    ap.add_argument("--image-size", type=int, default=32, help="view size (the audio does not depend on it)")
    ap.add_argument("--chunk", type=int, default=None,
                    help="TapBank.render_chunk of the chunked render (default: the backend's, 4 on a CPU)")
    ap.add_argument("--parts", nargs="+", default=["rt60", "render", "env", "memory"],
                    choices=["rt60", "render", "env", "memory"])
    ap.add_argument("--truncated-fft", type=int, nargs="*", default=[],
                    help="FFT lengths of the truncated-RIR approximation to measure against the exact render")
    args = ap.parse_args()
    print(json.dumps(machine(args)), flush=True)
    for family in args.family:
        if "rt60" in args.parts:
            scenes = load_procedural(family, "train", image_size=args.image_size)
            rt60 = np.concatenate([room_tails(p.plan, SAMPLE_RATE[family])[0] for p in scenes])
            print(json.dumps({"bench": "rt60", "family": family, "rooms": int(rt60.size),
                              "median_s": round(float(np.median(rt60)), 2),
                              "p10_s": round(float(np.percentile(rt60, 10)), 2),
                              "p90_s": round(float(np.percentile(rt60, 90)), 2), "max_s": round(float(rt60.max()), 2)}),
                  flush=True)
        data = load_data(family, "train", "procedural", "heard", image_size=args.image_size)
        bank, taps = data.bank, data.audio
        if "render" in args.parts:
            for b in args.batch:
                chunk = resolve_render_chunk(args.chunk)
                ms, diff = bench_render_ab(bank, taps, b, args.repeats, chunk)
                print(json.dumps({"bench": "render", "family": family, "batch": b, "chunk": chunk,
                                  "ms_per_obs": round(ms["chunked"][0], 3),
                                  "unchunked_ms_per_obs": round(ms["unchunked"][0], 3),
                                  "placeholder_ms_per_obs": round(ms["placeholder"][0], 4),
                                  "min_ms_per_obs": round(ms["chunked"][1], 3),
                                  "unchunked_min_ms_per_obs": round(ms["unchunked"][1], 3),
                                  "speedup_median": round(ms["unchunked"][0] / ms["chunked"][0], 2),
                                  "speedup_paired_median": round(ms["paired_ratio"][0], 2),
                                  "fft_floor_ms_per_obs": round(ms["fft_floor"][0], 3),
                                  "fft_floor_min_ms_per_obs": round(ms["fft_floor"][1], 3),
                                  "cpu_ms_per_obs": round(ms["chunked"][2], 3),
                                  "unchunked_cpu_ms_per_obs": round(ms["unchunked"][2], 3),
                                  "fft_floor_cpu_ms_per_obs": round(ms["fft_floor"][2], 3),
                                  "max_abs_diff": diff, "repeats": args.repeats,
                                  "loadavg": [round(x, 2) for x in os.getloadavg()],
                                  "backend": jax.default_backend()}), flush=True)
        for fft_len in args.truncated_fft:
            approx = load_data(family, "train", "procedural", "heard", image_size=args.image_size, fft_len=fft_len).audio
            b = max(args.batch)
            ms, err, rt60_worst, ok = bench_truncated(bank, taps, approx, b, args.repeats)
            print(json.dumps({"bench": "truncated", "family": family, "batch": b, "fft_len": fft_len,
                              "ir_ms": round(1e3 * approx.ir_samples / approx.sample_rate, 1),
                              "ms_per_obs": round(ms["truncated"][0], 3), "exact_ms_per_obs": round(ms["exact"][0], 3),
                              "speedup_paired_median": round(ms["paired_ratio"][0], 2),
                              "cpu_ms_per_obs": round(ms["truncated"][2], 3), "exact_cpu_ms_per_obs": round(ms["exact"][2], 3),
                              "max_abs_err": round(err, 5), "rt60_of_worst_s": round(rt60_worst, 2),
                              "fraction_within_test_bound": round(ok, 3),
                              "loadavg": [round(x, 2) for x in os.getloadavg()]}), flush=True)
            del approx
        if "env" in args.parts:
            env = AVNavEnv(bank, EnvConfig(modality="blind"))
            rendered, compile_s = bench_jax(env, env.default_params.replace(audio=taps), args.envs, args.steps,
                                            args.repeats, True)
            unchunked, _ = bench_jax(env, env.default_params.replace(audio=taps.replace(render_chunk=0)), args.envs,
                                     args.steps, args.repeats, True)
            placeholder, _ = bench_jax(env, env.default_params, args.envs, args.steps, args.repeats, True)
            print(json.dumps({"bench": "env", "family": family, "num_envs": args.envs, "modality": "blind",
                              "rendered_steps_per_s": round(rendered, 1),
                              "rendered_unchunked_steps_per_s": round(unchunked, 1),
                              "placeholder_steps_per_s": round(placeholder, 1),
                              "ms_per_step_rendered": round(1e3 / rendered, 3), "compile_s": round(compile_s, 2)}),
                  flush=True)
            del env
        del bank, taps, data
        if "memory" not in args.parts:
            continue
        for split in ("train", "val", "test"):
            for sound_split in ("telephone", "heard", "unheard"):
                t0 = time.perf_counter()
                data = load_data(family, split, "procedural", sound_split, image_size=args.image_size)
                bank, taps = data.bank, data.audio
                load_s = time.perf_counter() - t0
                slots, nodes = bank.node_mask.shape
                _, frames, _ = spectrogram_shape(taps.num_samples)
                clip_bytes = taps.clip_spectra.nbytes
                print(json.dumps({
                    "bench": "memory", "family": family, "split": split, "sound_split": sound_split,
                    "scenes": slots, "max_nodes": nodes, "sounds": taps.num_sounds,
                    "audio_MB": round(taps.nbytes / 1e6, 1), "taps_MB_per_slot": round((taps.nbytes - clip_bytes) / slots / 1e6, 2),
                    "clips_MB": round(clip_bytes / 1e6, 2),
                    "dense_f16_tables_one_sound_MB": round(slots * nodes * 4 * nodes * 65 * frames * 2 * 2 / 1e6),
                    "load_s": round(load_s, 1),
                }), flush=True)
                del bank, taps, data


if __name__ == "__main__":
    main()
