"""The data layer: ``data.load`` gives, for every source, the bank, audio source and description the
scene and audio modules give when assembled by hand (the code path runs.build_env,
sets.load_scenes and tap_bank.procedural_audio_bank each spelled out before data.load), and the
import graph of scenes/, audio/ and data/ has no cycle and points one way."""

import ast
import pathlib

import jax
import numpy as np
import pytest

from fsaavn_jax import data
from fsaavn_jax.audio.placeholder import PlaceholderAudio
from fsaavn_jax.audio.tap_bank import TapBank, procedural_tap_bank
from fsaavn_jax.cli_errors import UsageError
from fsaavn_jax.data import soundspaces as ss
from fsaavn_jax.scenes import SceneBank, builtin_scenes, from_ascii, sets

IMG = 8


def assert_same_leaves(a, b):
    """Two pytrees with the same structure and bit-identical leaves."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------------------------- text maps
@pytest.mark.parametrize("env, rate", [("replica", 44100), ("mp3d", 16000)])
def test_builtin_maps_and_the_tiny_room_serve_the_placeholder(env, rate):
    got = data.load(env, "train", "builtin", image_size=IMG)
    scenes = builtin_scenes(env, image_size=IMG)
    bank = SceneBank.stack(scenes)
    assert_same_leaves(got.bank, bank)
    assert isinstance(got.audio, PlaceholderAudio) and got.audio.sound_names == ("placeholder",)
    assert_same_leaves(got.audio, PlaceholderAudio.for_bank(bank))
    assert got.description == f"{len(scenes)} built-in text maps (placeholder views and audio)"
    assert [s.name for s in got.scenes] == [s.name for s in scenes] and got.source == "builtin"
    assert got.episodes is None and got.procedural is None and got.report is None

    tiny = data.load(env, "test", "tiny", image_size=IMG)
    room = from_ascii("#######\n#.....#\n#.....#\n#.....#\n#######", grid_size=1.0, name="tiny_room",
                      sample_rate=rate, image_size=IMG)
    assert room.num_nodes == 15 and tiny.bank.num_slots == 1
    assert_same_leaves(tiny.bank, SceneBank.stack([room]))
    assert_same_leaves(tiny.audio, PlaceholderAudio.for_bank(tiny.bank))
    assert tiny.description == "tiny_room (text map, placeholder views and audio)"


def test_the_placeholder_is_what_env_params_would_have_built_from_none():
    """build_env now hands EnvParams the placeholder source instead of None: the same source."""
    from fsaavn_jax.envs import AVNavEnv

    got = data.load("replica", "train", "builtin", image_size=IMG)
    resolved = AVNavEnv(got.bank).default_params.replace(audio=None).audio  # EnvParams' own None path
    assert type(resolved) is type(got.audio)
    assert_same_leaves(resolved, got.audio)


def test_build_env_passes_a_placeholder_source_for_text_maps():
    from fsaavn_jax.runs import build_env, resolve
    from fsaavn_jax.train import parse_args

    _, params, where = build_env(resolve(parse_args(["--preset", "tiny", "--image-size", str(IMG), "--name", "x"])))
    assert isinstance(params.audio, PlaceholderAudio)
    assert params.audio.binaural_gain is params.bank.binaural_gain  # the bank's array, not a copy
    assert where == "tiny_room (text map, placeholder views and audio)"


# -------------------------------------------------------------------------------- procedural
@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("scene-cache")


@pytest.mark.parametrize("split, sound_split, subset, want_subset", [
    ("val", "telephone", None, "val"), ("val", "heard", "test", "test"), ("all", "unheard", None, "train")])
def test_procedural_scenes_with_their_rendered_audio(cache, split, sound_split, subset, want_subset):
    got = data.load("replica", split, "procedural", sound_split, sound_subset=subset, image_size=IMG, indices=[1],
                    cache_dir=cache, max_nodes=160, num_slots=2)
    procedural = sets.load_procedural("replica", split, image_size=IMG, indices=[1], cache_dir=cache)
    bank = SceneBank.stack([p.scene for p in procedural], max_nodes=160, num_slots=2)
    taps = procedural_tap_bank(procedural, bank, sound_split, want_subset)
    assert_same_leaves(got.bank, bank)
    assert isinstance(got.audio, TapBank) and got.audio.sound_names == taps.sound_names
    assert_same_leaves(got.audio, taps)
    assert got.description == (f"1 procedural replica {split} scenes, {taps.num_sounds} "
                               f"{sound_split}/{want_subset} sound(s), rendered binaural audio")
    assert got.source == "procedural" and got.episodes is None
    assert [p.scene.name for p in got.procedural] == [s.name for s in got.scenes] == [procedural[0].scene.name]


def test_procedural_scenes_with_the_placeholder_and_the_auto_notice(cache, capsys, monkeypatch):
    monkeypatch.delenv("SOUNDSPACES_DATA", raising=False)
    got = data.load("mp3d", "test", "auto", image_size=IMG, indices=[0], cache_dir=cache, audio="placeholder")
    err = capsys.readouterr().err
    assert err == ("fsaavn_jax: no SoundSpaces data (--data-dir or $SOUNDSPACES_DATA); using the procedural mp3d "
                   "scenes\n")
    bank = SceneBank.stack([p.scene for p in sets.load_procedural("mp3d", "test", image_size=IMG, indices=[0],
                                                                  cache_dir=cache)])
    assert_same_leaves(got.bank, bank)
    assert_same_leaves(got.audio, PlaceholderAudio.for_bank(bank))
    assert got.description == "1 procedural mp3d test scenes, placeholder audio (no acoustics)"


def test_arguments_are_checked():
    for kw, what in [(dict(env="gibson"), "unknown env"), (dict(source="habitat"), "unknown scene source"),
                     (dict(audio="lookup"), "unknown audio"), (dict(sound_split="loud"), "unknown sound split")]:
        args = dict(env="replica", split="train", source="builtin")
        args.update(kw)
        with pytest.raises(ValueError, match=what):
            data.load(args.pop("env"), args.pop("split"), **args)


# ------------------------------------------------------------------------------- SoundSpaces
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """An 8-node piece of procedural mp3d train scene 0 in the SoundSpaces layout."""
    root = tmp_path_factory.mktemp("data-ss")
    ps = ss.subscene(sets.load_procedural("mp3d", "train", image_size=16, indices=[0], cache_dir=root / "scenes")[0], 8)
    ss.export_soundspaces(ps, root / "data", "mp3d", sounds=("telephone",))
    return root


def test_soundspaces_source_is_the_loader_s_bank_table_and_episodes(exported, monkeypatch, capsys):
    monkeypatch.delenv("SOUNDSPACES_DATA", raising=False)
    root = exported
    bank, table, report = ss.load_soundspaces(root / "data", "mp3d", "train", image_size=16, cache_dir=root / "c")
    for source in ("soundspaces", "auto"):
        got = data.load("mp3d", "train", source, image_size=16, data_dir=root / "data", cache_dir=root / "c")
        assert got.source == "soundspaces"
        assert_same_leaves(got.bank, bank)
        assert_same_leaves(got.audio, table)
        assert_same_leaves(got.episodes, report.episode_table)
        assert got.description == (f"1 SoundSpaces mp3d train scenes from {root / 'data'}, 1 sound(s), "
                                   f"{report.episode_table.num_episodes} dataset episodes; RIR pairs missing "
                                   "(masked): 0")
        assert [s.name for s in got.scenes] == ["mp3d/" + report.scenes[0]] and got.report.scenes == report.scenes
    assert "no SoundSpaces data" not in capsys.readouterr().err
    # $SOUNDSPACES_DATA stands in for data_dir.
    monkeypatch.setenv("SOUNDSPACES_DATA", str(root / "data"))
    assert data.load("mp3d", "train", image_size=16, cache_dir=root / "c").source == "soundspaces"
    assert data.soundspaces_dir(None, "auto") == str(root / "data")
    monkeypatch.setenv("SOUNDSPACES_DATA", str(root))  # no metadata/ there: auto does not take it
    assert data.soundspaces_dir(None, "auto") is None and data.soundspaces_dir(None, "soundspaces") == str(root)


def test_soundspaces_refusals(exported, monkeypatch):
    monkeypatch.delenv("SOUNDSPACES_DATA", raising=False)
    where = dict(image_size=16, data_dir=exported / "data", cache_dir=exported / "c")
    with pytest.raises(UsageError, match="^--audio table applies to procedural scenes"):
        data.load("mp3d", "train", "auto", audio="table", **where)
    with pytest.raises(ValueError, match="sound subset must be the scene split"):
        data.load("mp3d", "train", "soundspaces", sound_subset="val", **where)
    with pytest.raises(ValueError, match="indices select procedural scenes"):
        data.load("mp3d", "train", "soundspaces", indices=[0], **where)
    with pytest.raises(FileNotFoundError, match="--scenes soundspaces needs --data-dir"):
        data.load("mp3d", "train", "soundspaces")


# ------------------------------------------------------------------------------ import graph
PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "fsaavn_jax"
LAYERS = ("scenes", "audio", "data")


def _module_imports() -> dict[str, set[str]]:
    """Every fsaavn_jax module of scenes/, audio/ and data/ -> the project modules it imports,
    at the top or inside a function (a lazy import is still an edge)."""
    names = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {}
    for name, path in names.items():
        if name.split(".")[1:2] and name.split(".")[1] not in LAYERS:
            continue
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("fsaavn_jax"):
                for alias in node.names:  # ``from pkg import module`` names the module
                    sub = f"{node.module}.{alias.name}"
                    edges.add(sub if sub in names else node.module)
            elif isinstance(node, ast.Import):
                edges.update(a.name for a in node.names if a.name.startswith("fsaavn_jax"))
        graph[name] = edges
    return graph


def _layer(module: str) -> str:
    return module.split(".")[1] if module.count(".") else ""


def test_layers_import_one_way():
    """scenes/ imports no audio/ or data/; audio/ builds on scenes/ but imports no data/."""
    graph = _module_imports()
    allowed = {"scenes": {"scenes"}, "audio": {"audio", "scenes"}, "data": set(LAYERS)}
    bad = [(m, t) for m, edges in graph.items() if _layer(m) in allowed for t in edges
           if _layer(t) in LAYERS and _layer(t) not in allowed[_layer(m)]]
    assert not bad, f"imports against the layering: {bad}"


def test_no_import_cycles_among_scenes_audio_and_data():
    graph = _module_imports()
    state = {}

    def visit(m, stack):
        state[m] = "open"
        for t in sorted(graph.get(m, ())):
            if state.get(t) == "open":
                raise AssertionError(f"import cycle: {' -> '.join(stack[stack.index(t):] + [t])}")
            if t in graph and t not in state:
                visit(t, stack + [t])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
