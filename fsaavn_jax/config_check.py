"""Checks of every ``TrainConfig`` value, before anything is built or compiled.

``problems(config)`` returns ``[(field, message)]`` for each value that is of the wrong type, out
of range, or does not fit the others (``--num-minibatches`` that does not divide
``--num-envs``, an image too small for the visual CNN, ...). ``check(config, where)`` raises one
error for the first: a ``UsageError`` naming the flag (``--num-envs must be a positive integer,
got -1``) for the command line, or a ``RunFileError`` naming the file and the field for a saved
``config.json``. The message of a flag says what is allowed, and nothing else is checked later:
a run that passes these checks does not fail on a value in JAX (docs/training.md, "Reliability").
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

from fsaavn_jax.cli_errors import UsageError
from fsaavn_jax.run_files import RunFileError

POSITIVE_INTS = ("num_envs", "num_steps", "num_updates", "update_epochs", "num_minibatches", "image_size",
                 "hidden_size", "max_episode_steps", "updates_per_chunk", "checkpoint_every", "keep_checkpoints",
                 "num_seeds", "capsule_size", "vit_size")
OPTIONAL_POSITIVE_INTS = ("num_scenes", "total_steps")
NONNEGATIVE_INTS = ("encoder_chunk", "seed")
# (lowest, highest, whether the lowest is allowed) of each float field; all must be finite.
FLOAT_RANGES = {
    "lr": (0.0, math.inf, False),
    "ent_coef": (0.0, math.inf, True),
    "clip_eps": (0.0, math.inf, False),
    "vf_coef": (0.0, math.inf, True),
    "max_grad_norm": (0.0, math.inf, False),
    "gamma": (0.0, 1.0, True),
    "gae_lambda": (0.0, 1.0, True),
    "p_move": (0.0, 1.0, True),
    "distance_reward_scale": (-math.inf, math.inf, True),
}
MAX_SEED = 2**31 - 1  # PRNGKey takes a 32-bit seed


def flag(field: str) -> str:
    return "--" + field.replace("_", "-")


def _type_problem(f: dataclasses.Field, value) -> str | None:
    """What is wrong with the type of ``value`` for field ``f`` (config.json can hold anything)."""
    kind = str(f.type)
    if value is None:
        return None if "None" in kind else "must be set"
    if "bool" in kind:
        return None if isinstance(value, bool) else f"must be true or false, got {value!r}"
    if "int" in kind:
        return None if isinstance(value, int) and not isinstance(value, bool) else f"must be an integer, got {value!r}"
    if "float" in kind:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return None if ok else f"must be a number, got {value!r}"
    if "tuple" in kind:
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
        return None if ok else f"must be a list of strings, got {value!r}"
    if "str" in kind:
        if not isinstance(value, str):
            return f"must be a string, got {value!r}"
        choices = f.metadata.get("choices")
        if choices and value not in choices:
            return f"must be one of {', '.join(choices)}, got {value!r}"
    return None


def _value_problem(field: str, value) -> str | None:
    if field in POSITIVE_INTS or (field in OPTIONAL_POSITIVE_INTS and value is not None):
        return None if value >= 1 else f"must be a positive integer, got {value}"
    if field in NONNEGATIVE_INTS:
        if value < 0:
            return f"must be 0 or more, got {value}"
        if field == "seed" and value > MAX_SEED:
            return f"must be below 2**31, got {value}"
    if field in FLOAT_RANGES:
        lo, hi, lo_ok = FLOAT_RANGES[field]
        if not math.isfinite(value):
            return f"must be a finite number, got {value}"
        if value < lo or (value == lo and not lo_ok) or value > hi:
            if hi == math.inf:
                return f"must be {'0 or more' if lo_ok else 'positive'}, got {value}"
            return f"must lie in [{lo:g}, {hi:g}], got {value}"
    return None


def _visual_kind(encoder: str) -> str:
    """The kind of the visual encoder of ``--encoder`` (cnn, vit or capsule: ``PolicyConfig.visual_kind``)."""
    from fsaavn_jax.models.policy import PolicyConfig

    return PolicyConfig(encoder=encoder).visual_kind


def _min_image_size(encoder: str) -> int:
    """The smallest square view the visual encoder accepts (SoundSpaces' visual CNN: 36 px)."""
    from fsaavn_jax.models.encoders import cnn_output_hw, visual_cnn_layers

    if _visual_kind(encoder) == "vit":
        return 16  # one 16x16 patch
    for size in range(1, 4096):
        try:
            cnn_output_hw(size, size, *visual_cnn_layers(size, size))
            return size
        except ValueError:
            continue
    return 1


def _encoders_of(kind: str, encoder: str, modality: str) -> tuple[str, ...]:
    """The policy's encoders of ``kind`` (``PolicyConfig.encoders_of``): the ViTs ``--vit-weights``
    initialises, the capsule encoders ``--capsule-size`` sizes."""
    from fsaavn_jax.models.policy import PolicyConfig

    return PolicyConfig(encoder=encoder, modality=modality).encoders_of(kind)


def _cross_problems(c) -> list[tuple[str, str]]:
    """Values that are each fine but do not fit together (only once every single value is valid)."""
    out = []
    if c.num_envs % c.num_minibatches:
        out.append(("num_minibatches", f"must divide --num-envs ({c.num_envs}): minibatches hold whole environment "
                                       f"sequences, got {c.num_minibatches}"))
    elif c.encoder_chunk:
        samples = c.num_envs // c.num_minibatches * c.num_steps
        if samples % c.encoder_chunk:
            out.append(("encoder_chunk", f"must divide a minibatch's {samples} samples (--num-steps x --num-envs / "
                                         f"--num-minibatches), got {c.encoder_chunk}"))
    if c.modality != "blind" and _visual_kind(c.encoder) in ("cnn", "vit") and c.image_size is not None:
        low = _min_image_size(c.encoder)
        if c.image_size < low:
            out.append(("image_size", f"must be at least {low} for the {c.encoder} visual encoder, got {c.image_size}"))
    capsule_size = getattr(c, "capsule_size", 128)  # config.json files written before the field: the paper's
    if capsule_size != 128:
        from fsaavn_jax.models.capsule import min_capsule_size

        if not _encoders_of("capsule", c.encoder, c.modality):
            out.append(("capsule_size", f"is for the capsule encoders (--encoder capsule-v, or capsule with audio), got "
                                        f"--encoder {c.encoder} with --modality {c.modality}"))
        elif capsule_size < min_capsule_size():
            out.append(("capsule_size", f"must be at least {min_capsule_size()} (the stem's output must hold one "
                                        f"9x9 primary-capsule window), got {capsule_size}"))
    vit_size = getattr(c, "vit_size", 224)  # likewise
    if vit_size != 224:
        from fsaavn_jax.models.vit import PRETRAINED_VIT_SIZE as PAPER, VIT_PATCH as PATCH

        if not _encoders_of("vit", c.encoder, c.modality):
            out.append(("vit_size", f"is for the ViT encoders (--encoder vit-v, or vit with audio), got --encoder "
                                    f"{c.encoder} with --modality {c.modality}"))
        elif vit_size % PATCH:
            out.append(("vit_size", f"must be a multiple of the ViT's {PATCH}-px patch, got {vit_size}"))
        elif c.vit_weights is not None:
            out.append(("vit_size", f"must be {PAPER} with --vit-weights (the pretrained position embeddings hold "
                                    f"{PAPER // PATCH}x{PAPER // PATCH} patches), got {vit_size}"))
    if c.vit_weights is not None and not _encoders_of("vit", c.encoder, c.modality):
        out.append(("vit_weights", f"needs a ViT encoder (--encoder vit-v, or vit), got --encoder {c.encoder} with "
                                   f"--modality {c.modality}"))
    if getattr(c, "precision", "f32") != "f32" and c.encoder != "cnn":
        out.append(("precision", f"{c.precision} covers the CNN encoders only (the ViT and capsule encoders run in "
                                 f"f32), got --encoder {c.encoder}"))
    if c.seed + c.num_seeds - 1 > MAX_SEED:
        out.append(("num_seeds", f"seeds {c.seed}..{c.seed + c.num_seeds - 1} pass 2**31 - 1"))
    if c.preset == "tiny" and (c.scenes != "auto" or c.data_dir is not None):
        what = f"--scenes {c.scenes}" if c.scenes != "auto" else f"--data-dir {c.data_dir}"
        out.append(("preset", f"tiny trains in its own text room; {what} does not apply (use --preset smoke or paper)"))
    if getattr(c, "audio", "render") == "table" and (c.preset == "tiny" or c.scenes in ("builtin", "soundspaces")):
        what = "--preset tiny" if c.preset == "tiny" else f"--scenes {c.scenes}"
        out.append(("audio", f"table precomputes the audio of procedural scenes; {what} has its own audio (use "
                             "--audio render, the default)"))
    from fsaavn_jax import agents  # the --agent's own rules (its fusion, encoder chunks, modality)

    out += agents.problems(c)
    return out


def problems(config) -> list[tuple[str, str]]:
    """[(field, what is wrong)] of a resolved ``TrainConfig`` (or one read from config.json)."""
    out = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        p = _type_problem(f, value)
        if p is None and value is not None and not isinstance(value, (str, tuple, list, bool)):
            p = _value_problem(f.name, value)
        if p:
            out.append((f.name, p))
    if out:
        return out
    return _cross_problems(config)


def check(config, where: str | None = None) -> None:
    """Raise for the first problem of ``config``: ``UsageError`` naming the flag, or (``where``:
    the config.json it came from) ``RunFileError`` naming the file and the field."""
    found = problems(config)
    if not found:
        return
    field, what = found[0]
    if where is None:
        raise UsageError(f"{flag(field)} {what}")
    raise RunFileError(f"{where}: {field} {what}")


def check_paths(config) -> None:
    """The paths of a new run: ``--name`` is one directory name, ``--out`` is (or can be made) a
    writable directory, ``--data-dir`` exists. Creates the (empty) run directory. Raises
    ``UsageError`` naming the flag."""
    if config.vit_weights is not None and not os.path.isfile(config.vit_weights):
        raise UsageError(f"--vit-weights {config.vit_weights}: no such file (nothing is downloaded: pass a local "
                         "ViT-Ti/16 224px .npz in vit_jax naming, see docs/training.md)")
    name = config.name
    if not name or name in (".", "..") or os.sep in name or (os.altsep and os.altsep in name):
        raise UsageError(f"--name must be one directory name (no '{os.sep}'), got {name!r}")
    out = os.path.abspath(config.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"--out {config.out} is not a directory")
    run_dir = os.path.join(out, name)
    # Make the run directory now and write into it: permission bits say little (root ignores
    # them) and a read-only mount only shows when written to.
    try:
        os.makedirs(run_dir, exist_ok=True)
        probe = os.path.join(run_dir, f".write-test-{os.getpid()}")
        with open(probe, "w"):
            pass
        os.unlink(probe)
    except OSError as e:
        raise UsageError(f"--out {config.out}: cannot write the run directory {run_dir} "
                         f"({e.strerror or type(e).__name__})") from None
    if config.data_dir is not None and not os.path.isdir(config.data_dir):
        raise UsageError(f"--data-dir {config.data_dir} is not a directory")
    if config.data_dir is not None and config.scenes == "auto" and not os.path.isdir(
            os.path.join(config.data_dir, "metadata")):
        raise UsageError(f"--data-dir {config.data_dir} holds no metadata/ folder: not SoundSpaces data "
                         "(--scenes auto would ignore it; see docs/soundspaces.md)")


def as_config(cls, saved: dict[str, Any], path: str):
    """``cls(**saved)`` for the dict of a config.json, or ``RunFileError`` naming the file."""
    if not isinstance(saved, dict):
        raise RunFileError(f"{path}: expected a JSON object of config fields, got {type(saved).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(saved) - known)
    if unknown:
        raise RunFileError(f"{path} has fields this version does not know: {unknown}")
    try:
        config = cls(**saved)
    except TypeError as e:
        raise RunFileError(f"{path}: {e}") from e
    check(config, where=path)
    return config
