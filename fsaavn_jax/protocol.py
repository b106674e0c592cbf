"""Experiment protocols: which rows the paper's tables have, and how each row is trained and evaluated.

A *protocol* fixes everything a table's numbers depend on besides the row itself: the training
schedule (the ``fsaavn_jax.train`` flags), the number of seeds, the evaluation episode set and
the scene families and sound splits the tables cover. A *row* is one trained configuration
(fusion, encoder, modality, hearing), or the uniform random policy, in one (family, sound split)
column. ``experiments/paper_tables.py`` trains and evaluates the rows of a protocol and writes the
tables; docs/results.md explains the protocols and holds their results.

* ``paper``: Table 4 of the paper exactly (128 px, 5 envs on Replica and 10 on Matterport3D,
  150-step rollouts, 40k / 60k updates, 4 PPO epochs of one minibatch, lr 2.5e-4), 5 seeds,
  1,000 test episodes x 5 trials, every family and sound split. Meant for GPUs.
* ``cpu``: a reduced protocol for a 2-core CPU. Every reduction and why is in docs/results.md;
  in short: 64 px views (the CNNs' cost falls 4x), 16 environments with 4 minibatches of 4
  environment sequences (each gradient step sees 4 x 150 = 600 samples, close to Table 4's 5 x
  150 = 750, at 4x the gradient steps per env step), a fixed env-step budget per seed sized from the
  measured learning curve, 3 seeds trained vmapped in one program, 200 test episodes x 1 trial per
  seed, Replica only, Telephone and Multiple unheard for Table 1 and Telephone for Tables 2, 3.
* ``smoke``: the whole pipeline (train, evaluate on unseen test scenes, tables) for one trained
  row and the random policy, 2 seeds, in about two minutes on 2 cores; the numbers mean nothing.
"""

from __future__ import annotations

import dataclasses
from typing import Any

# The paper's tables. Table 1 compares fusions with depth (the paper's "depth and sound input"),
# Table 2 visual modalities with FSA and Concat, Table 3 encoders with Concat (its caption row
# "SoundSpaces ... Concat"); "controls" are the rows a reader needs to see that the agent learned
# the task and uses the sound: the uniform random policy, audio only (blind), vision only (deaf).
TABLES = ("table1", "table2", "table3", "controls")
TABLE_TITLES = {
    "table1": "Table 1: fusion (depth and sound)",
    "table2": "Table 2: visual modality",
    "table3": "Table 3: encoders (Concat)",
    "controls": "Controls: does the agent learn, and does it use the sound?",
}
TABLE1_FUSIONS = ("fsa", "concat", "emul", "em")
# The paper's two waypoint baselines in Table 1 (agents.py, docs/baselines.md): their own networks.
TABLE1_AGENTS = ("avwan", "cmhm")
# The other readings of Eq. 1 (docs/fusion.md), in Table 1 beside the paper's four rows.
TABLE1_READINGS = ("fsa2", "fsa-cat", "fsa4", "fsa8")
TABLE2_MODALITIES = ("depth", "rgb", "rgbd", "blind")
TABLE2_FUSIONS = ("fsa", "concat")
TABLE3_ENCODERS = ("cnn", "vit-v", "capsule-v")
# FSAAVN itself, the uniform random policy, audio only (blind), vision only (deaf).
CONTROLS = ("fsaavn", "random", "blind", "deaf")

_FUSION_LABEL = {"fsa": "FSAAVN (FSA)", "concat": "SoundSpaces (Concat)", "emul": "SoundSpaces-EMul (EMul)",
                 "em": "SoundSpaces-EM (EM)", "fsa2": "FSAAVN (FSA, 2 modality tokens)",
                 "fsa-cat": "FSAAVN (FSA, (+) as concatenation)", "fsa4": "FSAAVN (FSA, 4 tokens)",
                 "fsa8": "FSAAVN (FSA, 8 tokens)"}
_ENCODER_LABEL = {"cnn": "CNN", "vit-v": "ViTScratch-V", "vit": "ViT", "capsule-v": "Capsule-V", "capsule": "Capsule"}


@dataclasses.dataclass(frozen=True)
class Row:
    """One trained configuration (or the random policy) in one (family, sound split) column."""

    env: str
    split: str
    fusion: str = "fsa"
    encoder: str = "cnn"
    modality: str = "depth"
    hearing: str = "binaural"
    audio: str = "render"  # training audio of procedural scenes: the per-step render or precomputed tables
    agent: str = "fsaavn"  # or a waypoint baseline (agents.WAYPOINT_AGENTS), which has its own network
    random: bool = False  # the uniform random policy: nothing is trained

    @property
    def key(self) -> str:
        """A directory name, unique per trained configuration (rows shared by tables train once)."""
        if self.random:
            return f"{self.env}-{self.split}-random"
        deaf = "-deaf" if self.hearing == "deaf" else ""
        table = "-table" if self.audio == "table" else ""
        net = f"{self.fusion}-{self.encoder}" if self.agent == "fsaavn" else self.agent
        return f"{self.env}-{self.split}-{net}-{self.modality}{deaf}{table}"

    @property
    def waypoint(self) -> bool:
        """A waypoint baseline's row: its env steps are decisions, trained at their own rate."""
        return self.agent != "fsaavn"

    @property
    def method(self) -> str:
        """The method's name: "FSAAVN (FSA, 2 modality tokens)", "SoundSpaces (Concat)", "AV-WaN"."""
        if self.random:
            return "uniform random policy"
        if self.agent != "fsaavn":
            from fsaavn_jax.agents import METHOD_NAMES

            return METHOD_NAMES[self.agent]
        return _FUSION_LABEL.get(self.fusion, self.fusion)

    @property
    def label(self) -> str:
        if self.random:
            return self.method
        what = self.method
        if self.encoder != "cnn":
            what += f", {_ENCODER_LABEL.get(self.encoder, self.encoder)}"
        what += f", {self.modality}"
        if self.hearing == "deaf":
            what += ", audio zeroed (vision only)"
        if self.audio == "table":
            what += ", trained on audio tables"
        return what

    def table_label(self, table: str) -> str:
        """The label without what every row of ``table`` shares, for a figure's or a side-by-side table's
        rows: the method in Table 1, the method and input in Table 2, the method and encoder in Table 3
        ("CNN" named), and in the controls what sets the row apart; never the audio source."""
        if self.random:
            return self.label
        method = self.method
        if table == "table2":
            return f"{method}, {self.modality}"
        if table == "table3":
            return f"{method}, {_ENCODER_LABEL.get(self.encoder, self.encoder)}"
        if table == "controls":
            return self.label.replace(", trained on audio tables", "").replace(", depth", "")
        return method

    def train_flags(self) -> dict[str, Any]:
        """The TrainConfig fields this row sets (the protocol sets the schedule)."""
        return dict(env=self.env, split=self.split, fusion=self.fusion, encoder=self.encoder,
                    modality=self.modality, hearing=self.hearing, audio=self.audio, agent=self.agent)


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How every row of a protocol is trained and evaluated.

    Attributes:
      name: paper, cpu or smoke.
      train: TrainConfig fields shared by every row (``num_envs``/``num_updates`` may be per family).
      per_env: family -> TrainConfig fields of that family (Table 4's 5 / 10 envs, 40k / 60k updates).
      per_agent: waypoint agent -> TrainConfig fields of its rows, applied after ``per_env``: the
        waypoint baselines' own schedules (``waypoint_schedule``).
      seeds: seeds per row, trained vmapped in one program.
      episodes, trials: the fixed test episode set of each seed's evaluation.
      envs: scene families covered.
      splits: table -> the sound splits its columns cover.
      expected_steps_per_s: the training rate (env-steps/s, all seeds of a row together) that
        ``--dry-run`` turns into wall-clock; where it was measured is in docs/results.md.
      expected_eval_steps_per_s: the same for evaluation.
      table_speedup: the factor by which a row trained on audio tables beats ``expected_steps_per_s``.
      one_core_steps_per_s: audio source -> the training rate of a step agent's seed in a process
        pinned to one core (``taskset -c K``) while another process trains on the other core, the
        cpu protocol's way of using a 2-core machine; empty: the whole-machine rates are used
        whatever the process's affinity. Measured per audio source, not derived from the
        whole-machine rate: the two differ by CPU and by source (docs/results.md).
      waypoint_decisions_per_s: waypoint agent -> audio source -> the training rate of its rows,
        in decisions/s (their ``env_steps`` are decisions).
      per_encoder: encoder (Table 3's) -> TrainConfig fields of its rows, applied last.
      encoder_slowdown: encoder -> how many times slower than a CNN row its rows train, dividing
        the rates above (measured where set).
      controls: which of ``CONTROLS`` the controls table has.
      table_audio: the (table, sound split) columns whose trained rows train on precomputed audio
        tables (``--audio table``) instead of the per-step render; every row is evaluated on the
        render. Only for splits of few sounds (a table holds every sound of the split).
    """

    name: str
    train: dict[str, Any]
    seeds: int
    episodes: int
    trials: int
    envs: tuple[str, ...]
    splits: dict[str, tuple[str, ...]]
    per_env: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    per_agent: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    expected_steps_per_s: float = 150.0
    table_speedup: float = 1.0  # how much faster a ``table_audio`` row trains (measured where set)
    one_core_steps_per_s: dict[str, float] = dataclasses.field(default_factory=dict)
    waypoint_decisions_per_s: dict[str, dict[str, float]] = dataclasses.field(
        default_factory=lambda: {a: {"table": 10.0, "render": 10.0} for a in TABLE1_AGENTS})
    expected_eval_steps_per_s: float = 300.0
    per_encoder: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    encoder_slowdown: dict[str, float] = dataclasses.field(default_factory=dict)
    controls: tuple[str, ...] = CONTROLS
    table_audio: frozenset = frozenset()

    def rows(self, table: str) -> list[Row]:
        """The rows of ``table`` in every (family, split) column of this protocol, table order."""
        if table not in TABLES:
            raise ValueError(f"unknown table {table!r}: one of {', '.join(TABLES)}")
        out = []
        for env in self.envs:
            for split in self.splits.get(table, ()):
                audio = "table" if (table, split) in self.table_audio else "render"
                if table == "table1":
                    out += [Row(env, split, fusion=f, audio=audio) for f in TABLE1_FUSIONS]
                    out += [Row(env, split, agent=a, audio=audio) for a in TABLE1_AGENTS]
                    out += [Row(env, split, fusion=f, audio=audio) for f in TABLE1_READINGS]
                elif table == "table2":
                    out += [Row(env, split, fusion=f, modality=m, audio=audio)
                            for m in TABLE2_MODALITIES for f in TABLE2_FUSIONS]
                elif table == "table3":
                    out += [Row(env, split, fusion="concat", encoder=e, audio=audio) for e in TABLE3_ENCODERS]
                else:
                    control = {"fsaavn": Row(env, split, fusion="fsa"), "random": Row(env, split, random=True),
                               "blind": Row(env, split, fusion="fsa", modality="blind"),
                               "deaf": Row(env, split, fusion="fsa", hearing="deaf")}
                    out += [control[c] for c in self.controls]
        return out

    def train_config(self, row: Row) -> dict[str, Any]:
        """Every TrainConfig field this protocol and row set, for ``fsaavn_jax.train``."""
        return {**self.train, **self.per_env.get(row.env, {}), **self.per_agent.get(row.agent, {}),
                **self.per_encoder.get(row.encoder, {}), **row.train_flags(), "num_seeds": self.seeds}

    def steps_per_s(self, row: Row, one_core: bool = False) -> float:
        """The training rate ``--dry-run`` expects for ``row`` (decisions/s for a waypoint agent);
        ``one_core``: in a process pinned to one core, where ``one_core_steps_per_s`` has a rate."""
        if row.waypoint:  # measured on one core beside another training process: used for both
            return self.waypoint_decisions_per_s[row.agent][row.audio]
        # A deaf row's env serves zeros and renders nothing, whatever its audio source: it trains
        # at least as fast as a table row (the Telephone deaf seeds: 241-307 env-steps/s, shared).
        audio = "table" if row.hearing == "deaf" else row.audio
        if one_core and audio in self.one_core_steps_per_s:
            rate = self.one_core_steps_per_s[audio]
        else:
            rate = self.expected_steps_per_s * (self.table_speedup if audio == "table" else 1.0)
        return rate / self.encoder_slowdown.get(row.encoder, 1.0)

    def num_updates(self, row: Row) -> int:
        """PPO updates one seed of ``row`` trains for (0 for the random policy): ``total_steps``
        rounded up to whole rollouts of ``num_envs x num_steps``, as ``fsaavn_jax.train`` does."""
        if row.random:
            return 0
        cfg = self.train_config(row)
        if cfg.get("total_steps"):
            return -(-cfg["total_steps"] // (cfg["num_envs"] * cfg["num_steps"]))
        return cfg["num_updates"]

    def env_steps(self, row: Row) -> int:
        """Env steps one seed of ``row`` trains for (0 for the random policy); a waypoint agent's
        are its decisions (each one up to 10 low-level steps)."""
        if row.random:
            return 0
        cfg = self.train_config(row)
        return cfg["num_envs"] * cfg["num_steps"] * self.num_updates(row)


def as_flags(fields: dict[str, Any]) -> list[str]:
    """TrainConfig fields as ``python -m fsaavn_jax.train`` flags: {"num_envs": 16} -> ["--num-envs", "16"]."""
    out = []
    for k, v in fields.items():
        out += [f"--{k.replace('_', '-')}", str(v)]
    return out


def unique_rows(protocol: Protocol, tables) -> list[Row]:
    """The rows of ``tables`` with the ones they share listed once, in first-seen order."""
    seen: dict[str, Row] = {}
    for t in tables:
        for r in protocol.rows(t):
            seen.setdefault(r.key, r)
    return list(seen.values())


# The waypoint baselines train for a quarter of the step agents' PPO updates, as their reference
# configs do: facebookresearch/sound-spaces ss_baselines/av_wan/config/audionav/{replica,mp3d}/train_*.yaml
# have NUM_UPDATES 10000 of NUM_PROCESSES 5 x num_steps 150 decisions on both families, where
# av_nav's train_telephone/*.yaml have 40000 (CMHM's config keeps AV-WaN's 10000, docs/baselines.md).
# One decision walks up to 10 low-level steps, so the quarter still sees about as many low-level
# steps as a step agent's budget.
WAYPOINT_UPDATE_FRACTION = 4


def waypoint_schedule(**fields) -> dict[str, dict[str, Any]]:
    """``Protocol.per_agent`` giving every waypoint baseline of Table 1 the same ``fields``."""
    return {a: dict(fields) for a in TABLE1_AGENTS}


# Table 4 of the paper (appendix B): 150-step rollouts, 4 epochs, 1 minibatch, lr 2.5e-4, clip 0.1,
# 512-wide GRU, 128 px, 500-step episodes; 5 envs / 40k updates on Replica, 10 / 60k on MP3D.
_PAPER = Protocol(
    name="paper",
    train=dict(preset="paper", scenes="auto", num_steps=150, image_size=128, hidden_size=512, lr=2.5e-4,
               update_epochs=4, num_minibatches=1, max_episode_steps=500, updates_per_chunk=10,
               checkpoint_every=500),
    per_env={"replica": dict(num_envs=5, num_updates=40_000), "mp3d": dict(num_envs=10, num_updates=60_000)},
    per_agent=waypoint_schedule(num_envs=5, num_updates=40_000 // WAYPOINT_UPDATE_FRACTION),
    seeds=5, episodes=1000, trials=5, envs=("replica", "mp3d"),
    splits={t: ("telephone", "heard", "unheard") for t in TABLES},
    expected_steps_per_s=100.0,  # 128 px on this 2-core CPU (docs/benchmarks.md: 63-131); a GPU is far faster
    # AV-WaN at 200 cells, 16 envs, 64 px, one core (bench_waypoint, docs/baselines.md): 2,400 decisions
    # in a 83 s rendered rollout + a 182 s update; 128 px and 5 envs are not measured. CMHM estimated from
    # its pooled-map update (337 s) plus what the 200-cell map CNN adds to AV-WaN's (182 - 24.6 s) and
    # its 103 s rendered rollout: 2,400 decisions in about 600 s.
    waypoint_decisions_per_s={"avwan": {"table": 9.0, "render": 9.0}, "cmhm": {"table": 4.0, "render": 4.0}},
    expected_eval_steps_per_s=60.0,
)

# The cpu protocol; docs/results.md gives the measurements each number comes from. The budget:
# the probe run (FSA, depth, Telephone) jumped from a training SRT below 0.1 to 0.3-0.65 between
# 220k and 260k env steps and had a test-scene SRT of 0.48 at 264k; twice that covers seeds that
# jump later.
CPU_STEPS_PER_SEED = 480_000
_CPU = Protocol(
    name="cpu",
    train=dict(preset="paper", scenes="procedural", num_envs=16, num_steps=150, image_size=64, hidden_size=512,
               lr=2.5e-4, update_epochs=4, num_minibatches=4, max_episode_steps=500,
               total_steps=CPU_STEPS_PER_SEED, updates_per_chunk=2, checkpoint_every=10, table_dtype="float16"),
    # The waypoint agents' maps at 0.2 m (gm_pool 2), as the 64 px views: their 200 x 200 map CNN is
    # 20x the step agents' per-sample work (docs/baselines.md has the measured cost).
    per_agent=waypoint_schedule(total_steps=CPU_STEPS_PER_SEED // WAYPOINT_UPDATE_FRACTION, gm_pool=2),
    seeds=3, episodes=200, trials=1, envs=("replica",),
    # The controls on both of Table 1's columns: on Multiple unheard only they show whether the agent uses
    # sounds it never heard (session 14: its FSA and Concat seeds reached 0.17-0.25 test SRT, against
    # 0.76-0.85 on Telephone); their FSAAVN row is Table 1's unheard one, trained once.
    splits={"table1": ("telephone", "unheard"), "table2": ("telephone",), "table3": ("telephone",),
            "controls": ("telephone", "unheard")},
    expected_steps_per_s=175.0,  # the probe's first minutes, machine to itself: 177-187 (docs/results.md, "The probe")
    # Whole training runs on float16 tables, session 8 (docs/results-log.md): the Concat seed on a mostly idle
    # machine 268 env-steps/s (1.53x the 175 above), the FSA seeds on a shared one 200-217. A single paired
    # update measured 2.01x (docs/benchmarks.md, session 6), which made --hours start seeds too late.
    table_speedup=1.5,
    # One process per core, the other core training too (docs/results-log.md, sessions 12-14, AMD EPYC): FSA seeds on
    # float16 tables trained 480k steps in 1,992-2,948 s (163-241/s; 200 the typical low end), rendered (the
    # unheard column) at 84-96/s beside benchmarks (session 14) and at 116-141/s (medians of four seeds,
    # session 15) with only the two seeds and short tests running: 110 plans a sitting that runs nothing
    # heavier beside its seeds. The 175 above is an Intel Xeon's one process on both cores; on the EPYC
    # that gives 120.5 rendered (session 14). Before these, --hours with taskset started seeds that ran past it.
    one_core_steps_per_s={"table": 200.0, "render": 110.0},
    # AV-WaN on the pooled map, one core, the other training: its Table 1 seeds trained 120k decisions
    # in 1,309-1,345 s on tables (89-92/s; bench_waypoint's parts, docs/baselines.md, gave 74); rendered,
    # the rollout's 150 decisions take 150 x 0.67 s (not trained yet; estimated from the parts).
    # CMHM, one core, the other training (bench_waypoint --agent cmhm --gm-pool 2 --ppo, docs/baselines.md):
    # update 337 s, rendered rollout 103 s per 2,400 decisions (5.5/s); on tables the rollout is estimated
    # at 27 s (AV-WaN's 7.8 s plus the upsampling's forward for 2,400 spectrograms), so 6.6/s.
    waypoint_decisions_per_s={"avwan": {"table": 90.0, "render": 19.0}, "cmhm": {"table": 6.6, "render": 5.5}},
    expected_eval_steps_per_s=250.0,  # first row's evaluation, 16 slots, rendered audio: 262-307 (docs/results-log.md)
    # Table 3's encoders on the first-generation EPYC, one core, the other training (docs/results-log.md, session 22).
    # The ViT resizes every view to 224 px (197 tokens): its PPO minibatch of 600 samples asked XLA for 43.9 GB
    # of temporaries, 3.8 GB over chunks of 50; per sample its forward + backward ran 73x slower than the CNN's
    # (bench_models.py, B = 16: 0.7 against 51.3 samples/s), so a seed is about 300 h of one core: a GPU's row.
    # Capsule-V resized the 64-px views to the paper's 128 and trained at 7.2-7.8 env-steps/s on tables, 12x
    # below the ~92 a CNN row is planned at there. The paper's views are 128 px, so its resize is the identity;
    # here the capsules see the protocol's own 64 px (session 25): forward + backward 2.7x the CNN's per sample
    # at 64 px against 15.6x when resized to 128 (bench_models.py --image-size 64, B = 160, Zen 5, one core
    # shared with a training seed; docs/benchmarks.md). The scratch ViT likewise sees the 64-px views without the
    # paper's upsampling to 224 (session 26): 16 patches + the class token instead of 197 tokens, and the
    # whole policy's forward + backward is 14.8x the CNN's per sample instead of 202x (bench_models.py
    # --image-size 64 --vit-size 64|224, B = 160, Zen 5, one core shared with a training seed). The upsampling
    # adds no information to a 64-px view, only tokens; the paper's 224 is what its pretrained ViT-Ti needs,
    # and ViTScratch-V has no pretrained weights.
    per_encoder={"vit-v": {"encoder_chunk": 50, "vit_size": 64}, "capsule-v": {"capsule_size": 64}},
    encoder_slowdown={"vit-v": 14.8, "capsule-v": 2.7},
    # The Telephone columns of Tables 1-3 train on float16 tables (docs/results.md, "Audio tables"):
    # the controls, trained on the render, keep the FSAAVN row that measures what the tables change.
    table_audio=frozenset({("table1", "telephone"), ("table2", "telephone"), ("table3", "telephone")}),
)

# Smoke: the smallest schedule that still trains, evaluates on unseen test scenes and tabulates.
_SMOKE = Protocol(
    name="smoke",
    train=dict(preset="smoke", scenes="procedural", num_envs=4, num_steps=16, num_updates=4, image_size=64,
               hidden_size=64, max_episode_steps=40, updates_per_chunk=2, checkpoint_every=4, num_scenes=2),
    seeds=2, episodes=8, trials=1, envs=("replica",),
    splits={"controls": ("telephone",)},
    expected_steps_per_s=100.0,
    expected_eval_steps_per_s=100.0,
    controls=("fsaavn", "random"),  # one trained row and the untrained one: the whole pipeline, in CI
)

PROTOCOLS = {p.name: p for p in (_PAPER, _CPU, _SMOKE)}


def get(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}: one of {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]
