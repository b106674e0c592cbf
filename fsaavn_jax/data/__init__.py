"""The data layer: which scenes and which audio a run trains or evaluates on, assembled in one place.

It sits above ``scenes/`` (the Scene contract and the scene sources that need no audio) and
``audio/`` (the audio sources, which build on scenes), and imports both; neither imports it.
``soundspaces.py`` is here because the SoundSpaces loader builds a SceneBank *and* its exact
spectrogram tables from the same files.
"""

from fsaavn_jax.data.sources import AUDIO, SOURCES, TINY_ROOM, Data, load, soundspaces_dir

__all__ = ["AUDIO", "SOURCES", "TINY_ROOM", "Data", "load", "soundspaces_dir"]
