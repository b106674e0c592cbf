"""``load``: the scenes, the audio source and a one-line description of one (env, split, source).

Every caller that needs "what a run trains or evaluates on" comes here: ``runs.build_env`` (so
training, evaluation, the notebooks through ``runs.load_run``, and the experiments that build a
run's env), and the experiments and tests that want a bank and its audio without a run. The
scene sources themselves live in ``scenes/`` (text maps, the procedural sets) and here
(``soundspaces.py``); the audio sources in ``audio/``. What this module owns is the choice
between them and their assembly into one ``SceneBank`` with the audio source that serves it.

Sources (``SOURCES``):

* ``tiny``: one 3x5 text-map room (the tiny preset), placeholder views and audio;
* ``builtin``: the family's built-in text maps (``scenes/ascii.py``), placeholder views and audio;
* ``procedural``: the procedural scene sets of ``scenes/sets.py``, with the audio of their floor
  plans, rendered every step (``audio="render"``: ``TapBank``) or precomputed
  (``audio="table"``: ``HostSpectrogramTable``), or only the placeholder (``audio="placeholder"``);
* ``soundspaces``: the SoundSpaces v1 download in ``data_dir`` (``data/soundspaces.py``), with
  its exact spectrogram tables and the split's own episodes;
* ``auto``: ``soundspaces`` when ``data_dir`` or ``$SOUNDSPACES_DATA`` holds a ``metadata/``
  folder, else ``procedural`` with a one-line notice on stderr.

Text maps have no floor plan: they always serve ``PlaceholderAudio``, whatever ``audio`` says.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Sequence

from fsaavn_jax.audio.acoustics import DEFAULT_TAPS
from fsaavn_jax.audio.placeholder import PlaceholderAudio
from fsaavn_jax.audio.procedural_table import procedural_host_table
from fsaavn_jax.audio.source import AudioSource
from fsaavn_jax.audio.sounds import SPLITS as SOUND_SPLITS
from fsaavn_jax.audio.tap_bank import procedural_tap_bank
from fsaavn_jax.cli_errors import UsageError
from fsaavn_jax.data.soundspaces import LoadReport, load_soundspaces
from fsaavn_jax.scenes.ascii import builtin_scenes, from_ascii
from fsaavn_jax.scenes.episodes import EpisodeTable
from fsaavn_jax.scenes.scene import Scene, SceneBank
from fsaavn_jax.scenes.sets import ENVS, ProceduralScene, load_procedural

SOURCES = ("auto", "soundspaces", "procedural", "builtin", "tiny")
AUDIO = ("render", "table", "placeholder")
DATA_ENV_VAR = "SOUNDSPACES_DATA"

# The tiny preset's room: small enough that a policy learns to catch the target in minutes.
TINY_ROOM = """
#######
#.....#
#.....#
#.....#
#######
"""


@dataclasses.dataclass(frozen=True, eq=False)
class Data:
    """What ``load`` returns: one bank of S slots and N_max nodes and the audio source that serves it.

    Attributes:
      bank: the ``SceneBank`` (slots in ``scenes`` order).
      audio: its audio source (``audio.source.AudioSource``; checked against ``bank``), never None.
      description: one line saying which scenes and sounds these are (``train.py`` prints it).
      scenes: the ``Scene`` of each real slot, in slot order (names and top-down maps, for plots).
      source: the source actually used ("tiny", "builtin", "procedural" or "soundspaces"; "auto"
        is resolved).
      episodes: the dataset's episode table (SoundSpaces), else None: resets draw uniformly.
      procedural: the ``ProceduralScene`` of each slot (floor plans, for the acoustics), or None.
      report: the SoundSpaces ``LoadReport`` (missing RIR pairs, cache hits, bytes), or None.
    """

    bank: SceneBank
    audio: AudioSource
    description: str
    scenes: tuple[Scene, ...]
    source: str
    episodes: EpisodeTable | None = None
    procedural: tuple[ProceduralScene, ...] | None = None
    report: LoadReport | None = None


def soundspaces_dir(data_dir, source: str) -> str | None:
    """The SoundSpaces data root to use: ``data_dir``, else ``$SOUNDSPACES_DATA``; with
    ``source="auto"`` only when it holds ``metadata/`` (None otherwise)."""
    path = data_dir or os.environ.get(DATA_ENV_VAR)
    if path is None:
        return None
    if source == "auto" and not os.path.isdir(os.path.join(path, "metadata")):
        return None
    return str(path)


def load(env: str, split: str, source: str = "auto", sound_split: str = "telephone", *,
         sound_subset: str | None = None, audio: str = "render", image_size: int = 128,
         num_scenes: int | None = None, indices: Sequence[int] | None = None, data_dir=None, cache_dir=None,
         table_dtype: str = "uint8", max_nodes: int | None = None, num_slots: int | None = None,
         max_taps: int = DEFAULT_TAPS, fft_len: int = 0, progress: bool = False) -> Data:
    """The scenes of ``env``'s ``split`` from ``source``, with their audio: a ``Data``.

    Args:
      env: "replica" or "mp3d" (``scenes.sets.ENVS``).
      split: the scene split, "train", "val" or "test" ("all" for every procedural scene).
      source: one of ``SOURCES`` (module docstring).
      sound_split: "telephone", "heard" or "unheard" (``audio.sounds.SPLITS``).
      sound_subset: which subset of ``sound_split`` episodes draw from (train, val or test;
        default ``split``, "train" for the split "all"). SoundSpaces episodes fix their sounds,
        so there it must be ``split``.
      audio: procedural scenes only: "render" (every step, ``TapBank``), "table" (precomputed,
        ``HostSpectrogramTable`` of ``table_dtype``, cached under ``cache_dir``) or "placeholder"
        (levels from the scenes' ``binaural_gain``, no acoustics).
      image_size: side of the depth/RGB views.
      num_scenes, indices: keep the first n scenes / these positions within the split (indices:
        procedural scenes only).
      data_dir: the SoundSpaces data root (default ``$SOUNDSPACES_DATA``).
      cache_dir: root of the scene and table caches (default ``$FSAAVN_CACHE`` or
        ``~/.cache/fsaavn_jax``).
      max_nodes, num_slots: padding, as ``SceneBank.stack`` (fix them to swap chunks of a split
        without recompiling).
      max_taps, fft_len: the TapBank's taps per pair and FFT length (0: the exact one).
      progress: progress bars (and SoundSpaces' per-scene summary) on stderr.

    Raises:
      ValueError: an unknown env, source, audio or sound split; SoundSpaces with a sound subset
        other than its split, or whose every RIR pair is missing.
      UsageError: ``audio="table"`` where ``source="auto"`` found SoundSpaces data.
      FileNotFoundError: ``source="soundspaces"`` without a data root.
    """
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; choose one of {ENVS}")
    if source not in SOURCES:
        raise ValueError(f"unknown scene source {source!r}; choose one of {SOURCES}")
    if audio not in AUDIO:
        raise ValueError(f"unknown audio {audio!r}; choose one of {AUDIO}")
    if sound_split not in SOUND_SPLITS:
        raise ValueError(f"unknown sound split {sound_split!r}; choose one of {SOUND_SPLITS}")
    subset = sound_subset or ("train" if split == "all" else split)
    if source == "tiny":
        rate = 44100 if env == "replica" else 16000
        scenes = [from_ascii(TINY_ROOM, grid_size=1.0, name="tiny_room", sample_rate=rate, image_size=image_size)]
        return _text_maps(scenes, "tiny", "tiny_room (text map, placeholder views and audio)", max_nodes, num_slots)
    if source == "builtin":
        scenes = builtin_scenes(env, image_size=image_size)
        return _text_maps(scenes, "builtin", f"{len(scenes)} built-in text maps (placeholder views and audio)",
                          max_nodes, num_slots)
    root = soundspaces_dir(data_dir, source)
    if source == "soundspaces" or (source == "auto" and root is not None):
        return _soundspaces(root, env, split, sound_split, subset, audio=audio, image_size=image_size,
                            num_scenes=num_scenes, indices=indices, cache_dir=cache_dir, max_nodes=max_nodes,
                            num_slots=num_slots, progress=progress)
    if source == "auto":
        print(f"fsaavn_jax: no SoundSpaces data (--data-dir or ${DATA_ENV_VAR}); using the procedural "
              f"{env} scenes", file=sys.stderr)
    procedural = load_procedural(env, split, image_size=image_size, indices=indices, num_scenes=num_scenes,
                                 cache_dir=cache_dir, progress=progress)
    scenes = tuple(p.scene for p in procedural)
    bank = SceneBank.stack(scenes, max_nodes=max_nodes, num_slots=num_slots)
    count = f"{int(bank.scene_mask.sum())} procedural {env} {split} scenes"
    if audio == "placeholder":
        return Data(bank, PlaceholderAudio.for_bank(bank), f"{count}, placeholder audio (no acoustics)", scenes,
                    "procedural", procedural=tuple(procedural))
    if audio == "table":  # issue 14: precomputed spectrograms (audio/procedural_table.py)
        served = procedural_host_table(procedural, bank, sound_split, subset, progress=progress, dtype=table_dtype,
                                        cache_dir=cache_dir)
    else:
        served = procedural_tap_bank(procedural, bank, sound_split, subset, max_taps=max_taps, fft_len=fft_len)
    how = "precomputed (table)" if audio == "table" else "rendered"
    return Data(bank, served, f"{count}, {served.num_sounds} {sound_split}/{subset} sound(s), {how} binaural audio",
                scenes, "procedural", procedural=tuple(procedural))


def _text_maps(scenes: list[Scene], source: str, description: str, max_nodes, num_slots) -> Data:
    """Text maps: their bank and the placeholder audio built from its ``binaural_gain``."""
    bank = SceneBank.stack(scenes, max_nodes=max_nodes, num_slots=num_slots)
    return Data(bank, PlaceholderAudio.for_bank(bank), description, tuple(scenes), source)


def _soundspaces(data_dir, env, split, sound_split, subset, *, audio, image_size, num_scenes, indices, cache_dir,
                 max_nodes, num_slots, progress) -> Data:
    if audio == "table":  # --scenes auto found data: config_check could not know
        raise UsageError("--audio table applies to procedural scenes; SoundSpaces data is served from its own "
                         "tables (use --audio render, the default, or --scenes procedural)")
    if data_dir is None:
        raise FileNotFoundError("--scenes soundspaces needs --data-dir PATH (or $SOUNDSPACES_DATA): the folder "
                                "holding metadata/, binaural_rirs/, scene_observations/, sounds/ and datasets/")
    if subset != split:
        raise ValueError("SoundSpaces episodes fix the sounds of each split: the sound subset must be the "
                         f"scene split, got {subset!r} for {split!r}")
    if indices is not None:
        raise ValueError("indices select procedural scenes; SoundSpaces scenes are chosen with num_scenes")
    bank, table, report = load_soundspaces(data_dir, env, split, sound_split=sound_split, image_size=image_size,
                                           num_scenes=num_scenes, cache_dir=cache_dir, max_nodes=max_nodes,
                                           num_slots=num_slots, progress=progress)
    missing = sum(report.missing_rir_pairs.values())
    total = sum(a.total_pairs for a in report.audio.values())
    if total and missing == total:  # every sound would be silence: nothing to navigate by
        raise ValueError(f"{data_dir}: all {total} RIR pairs of the {env} {split} scenes are missing "
                         "(binaural_rirs/ holds none of them; see docs/soundspaces.md)")
    for name, a in report.audio.items():
        if a.total_pairs and a.missing_pairs == a.total_pairs:
            print(f"warning: {data_dir}: scene {name} has none of its {a.total_pairs} RIR pairs (silent there)",
                  file=sys.stderr)
    # Resets play the split's own episodes (SoundSpaces' starts, goals and sounds), not uniform draws.
    episodes = report.episode_table
    description = (f"{int(bank.scene_mask.sum())} SoundSpaces {env} {split} scenes from {data_dir}, "
                   f"{table.num_sounds} sound(s), {episodes.num_episodes} dataset episodes; RIR pairs missing "
                   f"(masked): {missing}")
    return Data(bank, table, description, tuple(report.scene_objects), "soundspaces", episodes=episodes,
                report=report)
