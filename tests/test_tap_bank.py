"""The environment's rendered audio (fsaavn_jax/audio/tap_bank.py) against independent computations."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import librosa
import numpy as np
import pytest
import scipy.signal
import skimage.measure

from fsaavn_jax.audio import acoustics as A
from fsaavn_jax.audio import sounds
from fsaavn_jax.audio.tap_bank import RENDER_CHUNK, TapBank, resolve_render_chunk, split_clips
from fsaavn_jax.data import load as load_data
from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.envs.avnav import sample_draws
from fsaavn_jax.envs.reference import ReferenceEnv, spectrogram_np
from fsaavn_jax.scenes import procedural as P
from fsaavn_jax.scenes.sets import load_procedural


def librosa_spectrogram(wave: np.ndarray) -> np.ndarray:
    """SoundSpaces' compute_spectrogram, literally: librosa STFT, block_reduce mean, log1p."""
    ears = [np.log1p(skimage.measure.block_reduce(
        np.abs(librosa.stft(np.asarray(x, np.float32), n_fft=512, hop_length=160, win_length=400, pad_mode="reflect")),
        block_size=(4, 4), func=np.mean)) for x in wave]
    return np.stack(ears, -1)


@pytest.fixture(scope="module", params=["replica", "mp3d"])
def procedural_audio(request):
    env = request.param
    data = load_data(env, "train", "procedural", "heard", image_size=16, num_scenes=2)
    bank, taps = data.bank, data.audio
    scenes = load_procedural(env, "train", image_size=16, num_scenes=2)
    acoustics = [A.scene_acoustics(p.plan, p.scene) for p in scenes]
    return env, bank, taps, scenes, acoustics


def test_fft_length_is_smooth_and_long_enough():
    assert A.fft_length(44100) == 92160 and A.fft_length(16000) == 32768
    for t in (1, 7, 400, 16000, 22050, 44100, 48000):
        n = A.fft_length(t)
        assert n >= 2 * t - 1
        m = n
        while m % 2 == 0:
            m //= 2
        assert m in (1, 3, 5, 9, 15, 45)


def test_env_audio_equals_scipy_convolution_and_librosa(procedural_audio):
    """Random (sound, receiver, heading, source): the jitted render equals scipy's convolution of the
    clip with the pair's binaural RIR followed by librosa's spectrogram."""
    env, bank, taps, scenes, acoustics = procedural_audio
    rate = taps.sample_rate
    names, clips = split_clips("heard", "train", rate)
    rng = np.random.default_rng(3)
    spec = jax.jit(taps.spectrogram)
    for _ in range(4):
        s = int(rng.integers(len(scenes)))
        n = scenes[s].scene.num_nodes
        r, t, h, snd = int(rng.integers(n)), int(rng.integers(n)), int(rng.integers(4)), int(rng.integers(len(names)))
        wave = A.render_binaural_np(heading=h, clip=clips[snd], sample_rate=rate, **acoustics[s].pair(r, t))
        want = librosa_spectrogram(wave)
        got = np.asarray(spec(s, r, h, t, snd))
        assert got.shape == want.shape == ((65, 69, 2) if env == "replica" else (65, 26, 2))
        assert np.abs(got - want).max() < 1e-4 * max(1.0, want.max())
        assert want.max() > 0.01, "the pair is audible"
        # The project's numpy spectrogram agrees with librosa too (the twin uses it).
        assert np.abs(spectrogram_np(wave) - want).max() < 1e-5


def test_render_chunk_defaults_to_chunks_on_cpu_only():
    """By default a batch is rendered in chunks on the CPU and whole on accelerators; an explicit
    chunk is kept on every backend."""
    assert resolve_render_chunk(None, "cpu") == RENDER_CHUNK > 1
    assert resolve_render_chunk(None, "gpu") == resolve_render_chunk(None, "tpu") == 0
    assert resolve_render_chunk(2, "gpu") == 2 and resolve_render_chunk(0, "cpu") == 0
    assert resolve_render_chunk(None) == (RENDER_CHUNK if jax.default_backend() == "cpu" else 0)


def test_evaluation_slots_are_few_only_for_the_cpu_render():
    """evaluate's default batch: 16 slots when a CPU renders the audio, 250 otherwise."""
    from types import SimpleNamespace

    from fsaavn_jax.evaluate import default_slots

    ac = A.scene_acoustics(symmetric_room(), None, 16000, positions=np.array([[1.0, 1.0], [2.0, 2.0]]))
    rendered = SimpleNamespace(audio=TapBank.stack([ac], sounds.synthesize("telephone", 16000)[None], ["telephone"]))
    placeholder = SimpleNamespace(audio=None)
    assert default_slots(rendered, "cpu") == 16 and default_slots(placeholder, "cpu") == 250
    assert default_slots(rendered, "gpu") == default_slots(placeholder, "gpu") == 250


def test_chunked_batch_render_equals_scipy_and_librosa(procedural_audio):
    """Vmapped, as the env renders it (``render_chunk`` observations at a time, a batch that is not
    a multiple of the chunk): every observation equals scipy's convolution + librosa, and the
    unchunked vmap (the path before chunking) gives the same values."""
    env, bank, taps, scenes, acoustics = procedural_audio
    assert taps.chunk_size > 1  # the CPU backend's default
    rate = taps.sample_rate
    names, clips = split_clips("heard", "train", rate)
    rng = np.random.default_rng(11)
    batch = taps.chunk_size + 2
    s = rng.integers(len(scenes), size=batch)
    n = np.array([scenes[i].scene.num_nodes for i in s])
    r, t = rng.integers(n), rng.integers(n)
    h, snd = rng.integers(4, size=batch), rng.integers(len(names), size=batch)
    args = tuple(jnp.asarray(x, jnp.int32) for x in (s, r, h, t, snd))
    got = np.asarray(jax.jit(jax.vmap(taps.spectrogram))(*args))
    unchunked = np.asarray(jax.jit(jax.vmap(taps.replace(render_chunk=0).spectrogram))(*args))
    assert np.abs(got - unchunked).max() < 1e-5
    for i in range(batch):
        wave = A.render_binaural_np(heading=int(h[i]), clip=clips[snd[i]], sample_rate=rate,
                                    **acoustics[s[i]].pair(int(r[i]), int(t[i])))
        want = librosa_spectrogram(wave)
        assert np.abs(got[i] - want).max() < 1e-4 * max(1.0, want.max())


def test_truncated_fft_approximation_is_the_truncated_rir(procedural_audio):
    """``fft_len`` renders the clip convolved with the RIR cut to its first ``fft_len - T + 1``
    samples, no more and no less: checked against scipy's convolution with the cut RIR."""
    env, bank, taps, scenes, acoustics = procedural_audio
    rate, T = taps.sample_rate, taps.num_samples
    names, clips = split_clips("heard", "train", rate)
    fft_len = {44100: 61440, 16000: 24576}[rate]  # 2^12 x 15 and 2^13 x 3: smooth, RIR 0.39 s / 0.54 s
    short = TapBank.stack(acoustics, clips, names, max_nodes=bank.max_nodes, num_slots=bank.num_slots, fft_len=fft_len)
    assert short.fft_size == fft_len and short.ir_samples == fft_len - T + 1
    rng = np.random.default_rng(5)
    b, a = A.head.head_shadow_lowpass(rate)
    for _ in range(3):
        s = int(rng.integers(len(scenes)))
        n = scenes[s].scene.num_nodes
        r, t, h, snd = int(rng.integers(n)), int(rng.integers(n)), int(rng.integers(4)), int(rng.integers(len(names)))
        p = acoustics[s].pair(r, t)
        hd, hl = A.impulse_responses_np(heading=h, sample_rate=rate, num_samples=T, **p)
        cut = short.ir_samples
        x = clips[snd].astype(np.float64)
        x_low = scipy.signal.lfilter(b, a, x)
        want = np.stack([scipy.signal.fftconvolve(x, hd[e, :cut])[:T] + scipy.signal.fftconvolve(x_low, hl[e, :cut])[:T]
                         for e in range(2)])
        got = np.asarray(jax.jit(short.waveform)(s, r, h, t, snd), np.float64)
        assert np.abs(got - want).max() < 1e-5 * max(1.0, np.abs(want).max())
        np.testing.assert_allclose(np.asarray(jax.jit(short.spectrogram)(s, r, h, t, snd)), librosa_spectrogram(want),
                                   atol=1e-4 * max(1.0, librosa_spectrogram(want).max()))
    with pytest.raises(ValueError, match="fft_len"):
        TapBank.stack(acoustics, clips, names, max_nodes=bank.max_nodes, num_slots=bank.num_slots, fft_len=T)


def test_twin_with_rendered_audio_agrees_step_for_step(procedural_audio):
    env_name, bank, taps, scenes, acoustics = procedural_audio
    env = AVNavEnv(bank, EnvConfig(modality="depth", reward="soundspaces"))
    params = env.default_params.replace(audio=taps, max_steps=12)
    _, clips = split_clips("heard", "train", taps.sample_rate)
    ref = ReferenceEnv([p.scene for p in scenes], params, "depth", "soundspaces", acoustics=acoustics, clips=clips)
    step = jax.jit(env.step_from_draws)
    reset = jax.jit(env.reset_from_draws)
    keys = jax.random.split(jax.random.PRNGKey(1), 40)
    draws = np.asarray(jax.vmap(sample_draws)(keys))
    state = reset(jnp.asarray(draws[0]), params)
    _, rst = ref.reset(draws[0])
    actions = np.random.default_rng(0).integers(0, 4, 39)
    actions[actions == 0] = 1  # few STOPs, long enough episodes; max_steps still ends some
    sounds_seen = set()
    for i, a in enumerate(actions):
        obs, state, _, done, info = step(jnp.asarray(draws[i + 1]), state, a, params)
        robs, rst, _, rdone, rinfo = ref.step(draws[i + 1], rst, int(a))
        assert bool(done) == rdone and int(state.sound) == rst.sound and int(info["sound"]) == rinfo["sound"]
        assert int(state.agent_node) == rst.agent_node and int(state.target_node) == rst.target_node
        np.testing.assert_allclose(np.asarray(obs["spectrogram"]), robs["spectrogram"], atol=2e-5, rtol=1e-4)
        sounds_seen.add(rst.sound)
    assert len(sounds_seen) >= 3, "episodes draw different sounds"


def symmetric_room():
    """An empty 12 x 9-cell room; inner faces x in [-0.2, 5.7]: mirror axis x = 2.75."""
    return P.build_floor_plan(np.zeros((12, 9), np.int32), ["living"], [], 0.5, 2.6, np.random.default_rng(0),
                              furnish=False, windows=False)


@pytest.mark.parametrize("rate", [44100, 16000])
def test_mirrored_positions_give_mirrored_observations(rate):
    plan = symmetric_room()
    # Receiver on the mirror axis facing north; sources mirrored about it (west = the left).
    pos = np.array([[2.75, 1.0], [2.75 - 1.5, 3.0], [2.75 + 1.5, 3.0], [2.75 - 0.5, 0.5], [2.75 + 0.5, 0.5]])
    ac = A.scene_acoustics(plan, None, rate, positions=pos)
    # The tail noise differs between the ears and between pairs (each pair and ear hears its own
    # realisation of the diffuse field), which no mirror maps onto itself; with one realisation for
    # every pair and ear the whole scene is mirror-symmetric.
    ac = dataclasses.replace(ac, tail_noise=np.repeat(ac.tail_noise[:1], 2, axis=0),
                             tail_shift=np.zeros_like(ac.tail_shift))
    clip = sounds.synthesize("telephone", rate)[None]
    taps = TapBank.stack([ac], clip, ["telephone"])
    spec = jax.jit(taps.spectrogram)
    north = 1
    for left, right in ((1, 2), (3, 4)):
        a, b = np.asarray(spec(0, 0, north, left, 0)), np.asarray(spec(0, 0, north, right, 0))
        np.testing.assert_allclose(a, b[..., ::-1], atol=1e-4 * a.max())
    # Channel 0 is the left ear: the western source is louder there. In this bare room the
    # reflections (alpha about 0.05) and the tail carry far more energy than the direct sound and
    # their interference decides the level difference of a narrowband ring, so the channel order is
    # checked on the direct sound alone.
    direct = A.scene_acoustics(plan, None, rate, positions=pos, max_order=0)
    dry = TapBank.stack([dataclasses.replace(direct, room_tail_amp=0 * direct.room_tail_amp)], clip, ["telephone"])
    energy = lambda h, s: (np.asarray(dry.waveform(0, 0, h, s, 0), np.float64) ** 2).sum(-1)  # noqa: E731
    for west in (1, 3):
        assert energy(north, west)[0] > 10 ** 0.2 * energy(north, west)[1]  # ILD > 2 dB
        assert energy(3, west)[1] > 10 ** 0.2 * energy(3, west)[0]  # facing south, west is on the right

def test_episode_sounds_follow_the_split():
    """Each episode's sound is uniform over the split's clips (chi-square) and only from them."""
    data = load_data("mp3d", "test", "procedural", "unheard", image_size=16, num_scenes=1)
    bank, taps = data.bank, data.audio
    assert taps.sound_names == tuple(sounds.split_sounds("unheard", "test")) and taps.num_sounds == 18
    env = AVNavEnv(bank, EnvConfig(modality="blind"))
    params = env.default_params.replace(audio=taps)
    states = jax.jit(jax.vmap(lambda k: env.reset(k, params)[1]))(jax.random.split(jax.random.PRNGKey(0), 3600))
    counts = np.bincount(np.asarray(states.sound), minlength=18)
    assert counts.size == 18 and counts.min() > 0
    chi2 = ((counts - 200.0) ** 2 / 200.0).sum()
    assert chi2 < 40.8  # 99.9th percentile of chi-square with 17 degrees of freedom
    # Telephone: one sound; the observation is rendered from it.
    tel = load_data("mp3d", "test", "procedural", "telephone", image_size=16, num_scenes=1).audio
    assert tel.sound_names == ("telephone",)
    want = np.fft.rfft(sounds.synthesize("telephone", 16000).astype(np.float64), n=A.fft_length(16000))
    np.testing.assert_allclose(np.asarray(tel.clip_spectra[0]), want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


def test_tap_bank_padding_matches_the_scene_bank_and_errors():
    scenes = load_procedural("replica", "val", image_size=16, num_scenes=2)
    acoustics = [A.scene_acoustics(p.plan, p.scene, 16000) for p in scenes]
    names, clips = split_clips("telephone", "val", 16000)
    taps = TapBank.stack(acoustics, clips, names, max_nodes=200, num_slots=3)
    assert taps.delays.shape[:3] == (3, 200, 200) and taps.node_room.shape == (3, 200)
    n0 = scenes[0].scene.num_nodes
    assert np.all(np.asarray(taps.gains[0, n0:]) == 0) and np.all(np.asarray(taps.gains[2]) == 0)
    np.testing.assert_array_equal(np.asarray(taps.delays[0, :n0, :n0]), acoustics[0].delays)
    with pytest.raises(ValueError, match="cannot hold"):
        TapBank.stack(acoustics, clips, names, max_nodes=10)
    with pytest.raises(ValueError, match="names"):
        TapBank.stack(acoustics, clips, ["a", "b"])
    with pytest.raises(ValueError, match="sample rates"):
        TapBank.stack([acoustics[0], A.scene_acoustics(scenes[1].plan, scenes[1].scene, 44100)], clips, names)
    from fsaavn_jax.scenes import SceneBank

    with pytest.raises(ValueError, match="slots"):
        taps.check_matches(SceneBank.stack([p.scene for p in scenes]))



@pytest.mark.parametrize("rate", [44100, 16000])
def test_lowpass_kernel_is_the_iir_filter_and_decays(rate):
    from fsaavn_jax.audio import head
    import scipy.signal

    g = head.lowpass_kernel(rate)
    b, a = head.head_shadow_lowpass(rate)
    x = np.random.default_rng(0).standard_normal(2000)
    np.testing.assert_allclose(np.convolve(x, g)[:2000], scipy.signal.lfilter(b, a, x), atol=1e-8)
    assert abs(g[-1]) < 1e-9 * np.abs(g).max()


def test_swap_scenes_swaps_the_audio_with_them():
    """Chunks of a split served in turn: the audio source must travel with its scenes."""
    import chex

    kw = dict(image_size=16, max_nodes=150, num_slots=1)
    a, b = (load_data("replica", "val", "procedural", "telephone", indices=[i], **kw) for i in (0, 1))
    (bank_a, taps_a), (bank_b, taps_b) = (a.bank, a.audio), (b.bank, b.audio)
    env = AVNavEnv(bank_a, EnvConfig(modality="blind"))
    params_a = env.default_params.replace(audio=taps_a)
    params_b = AVNavEnv.swap_scenes(params_a, bank_b, taps_b)
    assert params_b.audio is taps_b and params_b.bank is bank_b

    @jax.jit
    @chex.assert_max_traces(n=1)
    def first_obs(key, params):
        return env.reset(key, params)[0]["spectrogram"]

    key = jax.random.PRNGKey(0)
    a, b = first_obs(key, params_a), first_obs(key, params_b)
    assert not np.allclose(np.asarray(a), np.asarray(b)), "the other scene sounds different"
    with pytest.raises(ValueError, match="audio"):
        AVNavEnv.swap_scenes(params_a, bank_b)  # the old scenes' audio must not stay
    heard = load_data("replica", "val", "procedural", "heard", indices=[1], **kw).audio
    with pytest.raises(ValueError, match="differs"):
        AVNavEnv.swap_scenes(params_a, bank_b, heard)
