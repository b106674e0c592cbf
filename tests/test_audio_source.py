"""The audio-source interface: who implements it, the placeholder source, the one spectrogram shape,
and the shared heading/action conventions."""

import dataclasses
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax import conventions as C
from fsaavn_jax.audio.placeholder import PLACEHOLDER_LEVEL, PlaceholderAudio, placeholder_sound_template
from fsaavn_jax.audio.procedural_table import HostSpectrogramTable
from fsaavn_jax.audio.source import AudioSource, observation_shape
from fsaavn_jax.audio.spectrogram import spectrogram_shape
from fsaavn_jax.audio.spectrogram_table import SceneTable, SpectrogramTable
from fsaavn_jax.audio.tap_bank import TapBank
from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.envs.avnav import EnvParams
from fsaavn_jax.scenes import SceneBank, builtin_scenes, from_ascii

IMG = 8


@pytest.fixture(scope="module")
def replica():
    return builtin_scenes("replica", image_size=IMG)


@pytest.fixture(scope="module")
def small():
    """Two text maps of 10 and 6 nodes: dense tables of them are a few MB."""
    return [from_ascii("....\n.##.\n....", name="ring", image_size=IMG),
            from_ascii("...\n...", name="block", image_size=IMG)]


SOURCES = (PlaceholderAudio, TapBank, SpectrogramTable, HostSpectrogramTable)


@pytest.mark.parametrize("cls", SOURCES, ids=lambda c: c.__name__)
def test_every_source_has_the_interface_with_static_names_and_rate(cls):
    """Structurally (no inheritance): the protocol's methods, the spectrogram's five index arguments,
    and ``sound_names``/``sample_rate`` as static fields, so that they are part of the pytree's
    structure (another source of other sounds recompiles; one of the same swaps in)."""
    for name in ("spectrogram", "check_matches", "num_sounds"):
        assert hasattr(cls, name), name
    args = list(inspect.signature(cls.spectrogram).parameters)[1:]
    assert args == ["scene_idx", "receiver", "heading", "source", "sound"]
    static = {f.name for f in dataclasses.fields(cls) if not f.metadata.get("pytree_node", True)}
    assert {"sound_names", "sample_rate"} <= static


def _small_tables(bank: SceneBank, sounds=("a", "b")):
    """A SpectrogramTable and a HostSpectrogramTable of random values for ``bank``'s scenes."""
    rng = np.random.default_rng(0)
    rate = int(bank.sample_rate[0])
    nodes = [int(n) for n in np.asarray(bank.num_nodes)]
    tables = [SceneTable(values=rng.random((len(sounds), n, 4, n, *observation_shape(rate)), dtype=np.float32),
                         scale=np.ones(len(sounds), np.float32)) for n in nodes]
    masks = [np.asarray(bank.rir_mask[i, :n, :n]) for i, n in enumerate(nodes)]
    dev = SpectrogramTable.stack(tables, masks, sounds, rate, max_nodes=bank.max_nodes, num_slots=bank.num_slots)
    host = HostSpectrogramTable.from_tables(tables, sounds, rate, num_slots=bank.num_slots)
    return dev, host


def test_sources_are_audio_sources_and_serve_the_env(small):
    bank = SceneBank.stack(small, max_nodes=12, num_slots=3)
    env = AVNavEnv(bank, EnvConfig(modality="blind"))
    dev, host = _small_tables(bank)
    for source in (env.default_params.audio, dev, host):
        assert isinstance(source, AudioSource)
        source.check_matches(bank)
        params = env.default_params.replace(audio=source)
        assert params.num_sounds == source.num_sounds
        obs, st = env.reset(jax.random.PRNGKey(1), params)
        want = source.spectrogram(st.scene_idx, st.agent_node, st.heading, st.target_node, st.sound)
        np.testing.assert_array_equal(np.asarray(obs["spectrogram"]), np.asarray(want))
        assert obs["spectrogram"].shape == env.observation_space().spaces["spectrogram"].shape


def test_no_source_is_the_banks_placeholder(replica):
    """``audio=None`` (the default of a bare env; build_env now passes data.load's placeholder for text
    maps) becomes the placeholder of the bank, in EnvParams; its observation is the template scaled
    by the log level of the gains."""
    bank = SceneBank.stack(replica)
    env = AVNavEnv(bank)
    for params in (env.default_params, EnvParams(bank=bank), env.default_params.replace(audio=None, max_steps=9)):
        assert isinstance(params.audio, PlaceholderAudio)
        assert params.audio.binaural_gain is bank.binaural_gain  # the bank's array, not a copy
        assert params.audio.sound_names == ("placeholder",) and params.num_sounds == 1
    params = env.default_params
    obs, st = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    s, n, h, t = (int(x) for x in (st.scene_idx, st.agent_node, st.heading, st.target_node))
    gain = np.asarray(bank.binaural_gain[s, n, h, t])
    want = placeholder_sound_template(69)[:, :, None] * np.log1p(np.float32(PLACEHOLDER_LEVEL) * gain)
    np.testing.assert_allclose(np.asarray(obs["spectrogram"]), want, rtol=1e-6)
    # Unflattening (jit, tree_map) keeps the source; it does not rebuild it.
    again = jax.tree_util.tree_map(lambda a: a, params)
    assert isinstance(again.audio, PlaceholderAudio) and again.audio.binaural_gain is bank.binaural_gain


def test_swap_rebuilds_the_placeholder_from_the_new_bank(small):
    """The placeholder belongs to its bank like any source: a swap without a source takes the new
    bank's gains (never the old scenes'), and a source of another bank does not match."""
    bank_a = SceneBank.stack(small, max_nodes=12)
    bank_b = SceneBank.stack(small[::-1], max_nodes=12)
    env = AVNavEnv(bank_a)
    params_b = AVNavEnv.swap_scenes(env.default_params, bank_b)
    assert params_b.audio.binaural_gain is bank_b.binaural_gain
    with pytest.raises(ValueError, match="not the SceneBank's"):
        env.default_params.audio.check_matches(bank_b)
    with pytest.raises(ValueError, match="differs"):  # placeholder params, a table source: another type
        AVNavEnv.swap_scenes(env.default_params, bank_b, _small_tables(bank_b)[0])
    with pytest.raises(ValueError, match="shape"):
        PlaceholderAudio.for_bank(bank_a).check_matches(SceneBank.stack(small))


def test_one_spectrogram_shape(replica):
    """``audio.spectrogram.spectrogram_shape`` owns the shape; the scene's rate, the env, the placeholder
    and the recipe itself agree with it at both rates."""
    for family, frames in (("replica", 69), ("mp3d", 26)):
        scenes = builtin_scenes(family, image_size=IMG)
        rate = scenes[0].sample_rate
        shape = spectrogram_shape(rate)
        assert shape == observation_shape(rate) == (65, frames, 2)
        env = AVNavEnv(SceneBank.stack(scenes))
        assert env.observation_space().spaces["spectrogram"].shape == shape
        out = env.default_params.audio.spectrogram(*(jnp.int32(0),) * 5)
        assert out.shape == shape and out.dtype == jnp.float32
        deaf = AVNavEnv(SceneBank.stack(scenes), EnvConfig(hearing="deaf"))
        assert deaf.reset(jax.random.PRNGKey(0), deaf.default_params)[0]["spectrogram"].shape == shape


def test_conventions():
    """Heading h faces (cos(h pi/2), sin(h pi/2)); LEFT is counter-clockwise, RIGHT clockwise."""
    angles = np.arange(C.NUM_HEADINGS) * (np.pi / 2)
    np.testing.assert_array_equal(C.HEADING_STEPS, np.round(np.stack([np.cos(angles), np.sin(angles)], 1)))
    assert not C.HEADING_STEPS.flags.writeable
    for h in range(C.NUM_HEADINGS):
        left, right = C.HEADING_STEPS[(h + C.TURN_LEFT) % 4], C.HEADING_STEPS[(h + C.TURN_RIGHT) % 4]
        step = C.HEADING_STEPS[h]
        cross = lambda a, b: a[0] * b[1] - a[1] * b[0]  # sin of the turn from a to b
        assert cross(step, left) == 1 and cross(step, right) == -1  # +90 and -90 degrees
        np.testing.assert_array_equal(C.HEADING_STEPS[(h + C.TURN_BACK) % 4], -step)
    assert [C.ACTION_NAMES[a] for a in (C.STOP, C.FORWARD, C.LEFT, C.RIGHT)] == ["STOP", "FORWARD", "LEFT", "RIGHT"]
    assert len(C.ACTION_NAMES) == C.NUM_ACTIONS and len(C.HEADING_NAMES) == C.NUM_HEADINGS
