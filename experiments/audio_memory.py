"""Resident memory of the rendered audio (TapBank) of every split of a procedural family.

    python experiments/audio_memory.py --family mp3d

Prints one JSON line per scene split with all 102 sounds loaded: the taps (per slot and in total)
and the clip spectra per sound; a split's telephone or unheard bank is the taps plus that many
sounds' spectra. (``bench_audio.py`` also measures every sound split, and the render cost.)
"""
import argparse
import json
import time
from fsaavn_jax.data import load as load_data
ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--family", default="mp3d", choices=["replica", "mp3d"])
family = ap.parse_args().family
for split in ("train", "val", "test"):
    t0=time.perf_counter()
    data = load_data(family, split, "procedural", "heard", image_size=16)
    bank, taps = data.bank, data.audio
    slots, nodes = bank.node_mask.shape
    clip = taps.clip_spectra.nbytes
    print(json.dumps({"family": family, "split": split, "scenes": slots, "max_nodes": nodes, "audio_MB_heard": round(taps.nbytes/1e6,1),
        "taps_MB": round((taps.nbytes-clip)/1e6,1), "taps_MB_per_slot": round((taps.nbytes-clip)/slots/1e6,2),
        "clip_MB_per_sound": round(clip/102/1e6,3), "load_s": round(time.perf_counter()-t0,1)}), flush=True)
    del bank, taps, data
