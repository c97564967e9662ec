"""The teacher policy at training time: pi_T(a|s) = sum_k p_k pi_k(a|s).

p_k comes from a teacher source, pi_k is option k's scripted skill run on the live state (one-hot on
its action). Sources:

- ``labels``: the LLM's stored distribution for the agent's context (none if the context was never
  labelled: that step has no KL term);
- ``uniform`` (a control): uniform over the admissible options, what the skills alone give;
- ``oracle`` (a control): the scripted chooser's option;
- ``oracle:P`` (a control of known accuracy): the chooser's option with probability P, else uniform
  over the admissible options;
- ``oracle-local``, ``oracle-local:P``: the same with the local chooser, which decides for each agent
  on its own memory alone (``pipeline.oracle``): a perfect teacher a decentralised student can predict.

With a temperature T != 1 every source's p_k becomes p_k^(1/T), renormalised (T < 1 sharpens the
teacher, T > 1 softens it; argmax and zeros unchanged): the stored labels stay as the LLM gave them.
With ``vetoes`` (``train --avoid-failures``: the options that ended the exploratory episodes in failure
in a situation, ``pipeline.outcomes``) those options get p_k = 0 there first and the rest is
renormalised; a distribution with nothing else left is kept as it was. ``sharpen_where`` says where the
temperature acts: ``everywhere``; ``failing-envs``: everywhere if the filter took anything out anywhere,
else nowhere; ``failing-situations``: only where it took something out.
With ``where`` (``train --teach-only``: the (context, agent) pairs a labelled dataset holds, or those of
its N most visited situations) a control teaches there alone: the LLM's coverage with another teacher's
choices, or a coverage of one's choosing.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from llm4marl.datasets.store import Dataset
from llm4marl.envs import resolve
from llm4marl.errors import UserError
from llm4marl.pipeline.options import VOCABULARY, parse
from llm4marl.pipeline.outcomes import failing_options
from llm4marl.pipeline.situation import SituationTracker
from llm4marl.pipeline.skills import option_codes

N_ACTIONS = 7
CONTROLS = ("uniform", "oracle", "oracle-local")
#: teacher source -> the chooser its SituationTracker runs (pipeline.situation)
CHOOSERS = {"oracle": "full", "oracle-local": "local"}
#: (context_id, agent) -> (options, probabilities): one teacher's labels
LabelTable = dict[tuple[str, int], tuple[tuple[str, ...], list[float]]]
#: the teacher's temperature by default in an env whose exploratory episodes show options that fail, once
#: they are taken out (docs/results.md, "Where the teacher is sharpened"); elsewhere 1: as labelled
AUTO_TEMPERATURE = 0.25
#: where --teacher-temperature acts (``reshape``)
SHARPEN_WHERE = ("everywhere", "failing-envs", "failing-situations")


def parse_teacher(kind: str) -> tuple[str, float]:
    """``"labels"``, ``"uniform"``, ``"oracle"``, ``"oracle:0.5"``, ``"oracle-local:0.5"`` -> (source, P)."""
    if kind in ("labels", *CONTROLS):
        return kind, 1.0
    source, _, value = kind.partition(":")
    if source in CHOOSERS and value:
        try:
            p = float(value)
        except ValueError:
            p = -1.0
        if 0.0 <= p <= 1.0:
            return source, p
    raise UserError(f"unknown --teacher {kind!r}; choose labels, uniform, oracle, oracle-local, or oracle:P / "
                    f"oracle-local:P with P in [0, 1].")


def parse_teach_only(text: str) -> tuple[str, int]:
    """``"labelled"`` -> ("labelled", 0); ``"visited:2000"`` -> ("visited", 2000)."""
    kind, _, value = text.partition(":")
    if kind == "labelled" and not value:
        return kind, 0
    if kind == "visited" and value.isdigit() and int(value) > 0:
        return kind, int(value)
    raise UserError(f"unknown --teach-only {text!r}; choose labelled (where --labels has labels) or visited:N (its "
                    "N most visited situations, N >= 1).")


def teach_only(data: Path, text: str, table: LabelTable | None) -> frozenset[tuple[str, int]]:
    """The (context_id, agent) pairs ``--teach-only text`` keeps a control to: ``table``'s (the labels of
    ``data``), or every agent's in ``data``'s N most visited situations."""
    from llm4marl.pipeline.label import distinct_contexts

    kind, n = parse_teach_only(text)
    if kind == "labelled":
        return frozenset(table or {})
    top = list(distinct_contexts(Dataset.open(data)).items())[:n]
    return frozenset((cid, a) for cid, (texts, _) in top for a in range(len(texts)))


class TeacherPolicy:
    def __init__(self, kind: str,
                 table: Mapping[tuple[str, int], tuple[Sequence[str], Sequence[float]]] | None = None,
                 text_version: int = 1, temperature: float = 1.0,
                 vetoes: Mapping[tuple[str, int], frozenset[str]] | None = None,
                 sharpen_where: str = "everywhere",
                 where: frozenset[tuple[str, int]] | None = None) -> None:
        self.source, self.p = parse_teacher(kind)
        self.kind = kind
        #: the chooser the trackers must run for this teacher: "full", "local" or None
        self.chooser = CHOOSERS.get(self.source)
        if not temperature > 0:
            raise UserError(f"--teacher-temperature must be > 0 (1: the teacher as labelled), not {temperature}.")
        self.temperature = temperature
        #: the text version of the labels' context ids: trackers that look labels up must use it
        self.text_version = text_version
        if self.source == "labels" and table is None:
            raise UserError("--teacher labels needs --labels DATA (a labelled dataset).")
        self.table = table or {}
        #: (context_id, agent) -> options taken out of the teacher's distribution there (--avoid-failures)
        self.vetoes = vetoes or {}
        if sharpen_where not in SHARPEN_WHERE:
            raise UserError(f"unknown --sharpen-where {sharpen_where!r}; choose {', '.join(SHARPEN_WHERE)}.")
        self.sharpen_where = sharpen_where
        #: (context_id, agent) pairs outside which this teacher says nothing; None: everywhere
        self.where = None if where is None else set(where)  # a refresh's reach may grow it (train)
        self._coded: dict[tuple, tuple[np.ndarray, np.ndarray] | None] = {}

    def option_probs(self, tracker: SituationTracker, a: int) -> tuple[Sequence[str], Sequence[float]] | None:
        if self.where is not None and (tracker.context_id, a) not in self.where:
            return None
        veto = self.vetoes.get((tracker.context_id, a), frozenset())
        if self.source == "labels":
            found = self.table.get((tracker.context_id, a))
            return None if found is None else (found[0], self._reshape(*found, veto))
        options = tracker.options[a]
        uniform = [1.0 / len(options)] * len(options)
        if self.source == "uniform":
            return options, avoid(options, uniform, veto)
        chosen = tracker.oracle[a]
        probs = [(1.0 - self.p) * u + (self.p if o == chosen else 0.0) for o, u in zip(options, uniform, strict=True)]
        return options, self._reshape(options, probs, veto)

    def _reshape(self, options: Sequence[str], probs: Sequence[float], veto: frozenset[str]) -> Sequence[float]:
        return reshape(options, probs, veto, self.temperature, self.sharpen_where, bool(self.vetoes))

    def distribution(self, tracker: SituationTracker, a: int) -> np.ndarray | None:
        """pi_T(.|s) over the primitive actions for agent ``a``, or None without a teacher here."""
        coded = self._coded_probs(tracker, a)
        if coded is None:
            return None
        return tracker.skill_mixture(a, *coded)

    def has_label(self, tracker: SituationTracker, a: int) -> bool:
        """Whether there is a teacher for agent ``a`` here (cheap: the answer is kept per situation)."""
        return self._coded_probs(tracker, a) is not None

    def _coded_probs(self, tracker: SituationTracker, a: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The options with p > 0 as skill codes, and their p: computed once per distinct entry."""
        if self.where is not None and (tracker.context_id, a) not in self.where:
            return None
        if self.source == "labels":
            key: tuple = (tracker.context_id, a)
        elif self.source == "uniform":
            key = tracker.options[a]
        else:
            key = (tracker.options[a], tracker.oracle[a])
        if self.source != "labels" and (tracker.context_id, a) in self.vetoes:
            key = (*key, self.vetoes[(tracker.context_id, a)])
        if key in self._coded:
            return self._coded[key]
        found = self.option_probs(tracker, a)
        coded = None
        if found is not None:
            options, probs = found
            live = [i for i, p in enumerate(probs) if p > 0]
            if live:
                coded = (option_codes([parse(options[i]) for i in live]),
                         np.asarray([probs[i] for i in live], dtype=np.float64))
        if coded is not None or self.source != "labels":  # a missing label may be refreshed later
            self._coded[key] = coded
        return coded


def taught_as(filtered_by: Dataset | None, temperature: float | None
              ) -> tuple[dict[tuple[str, int], frozenset[str]] | None, float]:
    """The vetoes (``--avoid-failures``: the options ``filtered_by``'s exploratory episodes show to fail;
    None without a dataset to filter by) and the temperature (None: AUTO_TEMPERATURE if anything was
    taken out, else 1) of a teacher."""
    vetoes = None if filtered_by is None else failing_options(filtered_by)
    if temperature is None:
        temperature = AUTO_TEMPERATURE if vetoes else 1.0
    return vetoes, temperature


def avoid(options: Sequence[str], probs: Sequence[float], veto: frozenset[str]) -> Sequence[float]:
    """``probs`` with the options in ``veto`` at 0, renormalised; as they were if nothing else is left."""
    if not veto:
        return probs
    kept = [0.0 if o in veto else p for o, p in zip(options, probs, strict=True)]
    total = sum(kept)
    return [p / total for p in kept] if total > 0 else probs


def reshape(options: Sequence[str], probs: Sequence[float], veto: frozenset[str], temperature: float,
            where: str = "everywhere", env_fails: bool = False) -> Sequence[float]:
    """What the student is taught from a source's ``probs``: without ``veto``, then sharpened where
    ``where`` says (``env_fails``: the filter took something out somewhere in this env's data)."""
    probs = avoid(options, probs, veto)
    if where == "everywhere" or (where == "failing-envs" and env_fails) or (where == "failing-situations" and veto):
        probs = sharpen(probs, temperature)
    return probs


def sharpen(probs: Sequence[float], temperature: float) -> Sequence[float]:
    """``probs`` ** (1 / temperature), renormalised; zeros stay zero, ``probs`` itself at temperature 1."""
    if temperature == 1.0:
        return probs
    p = np.asarray(probs, dtype=np.float64)
    live = p > 0
    logits = np.where(live, np.log(np.where(live, p, 1.0)) / temperature, -np.inf)
    out = np.exp(logits - logits.max())
    return (out / out.sum()).tolist()


_MISSING = object()


def _describe(env_id: str, kwargs: dict[str, Any], keys: set[str]) -> str:
    shown = ", ".join(f"{k}={json.dumps(kwargs.get(k))}" for k in sorted(keys))
    return f"{env_id} ({shown})" if shown else env_id


def env_of_dataset(dataset: Dataset, env: str, env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The env kwargs to train or evaluate with against ``dataset``'s labels: the dataset's own when
    ``env_kwargs`` is empty, else ``env_kwargs`` checked against them. The env and its kwargs are
    part of what a label means, so another id or other kwargs are refused, naming both."""
    spec = resolve(env)
    have = dataset.manifest["env"]
    theirs = dict(have.get("kwargs", {}))
    if have["id"] == spec.id and not env_kwargs:
        env_kwargs = {k: v for k, v in theirs.items() if spec.defaults.get(k, _MISSING) != v}
    ours = spec.kwargs(**env_kwargs)
    if have["id"] != spec.id or ours != theirs:
        differ = set() if have["id"] != spec.id else {
            k for k in set(ours) | set(theirs) if ours.get(k, _MISSING) != theirs.get(k, _MISSING)}
        raise UserError(
            f"the labels in {dataset.root} were made on {_describe(have['id'], theirs, differ)}, this run is on "
            f"{_describe(spec.id, ours, differ)}: a label means what it says only in its own env; use the same "
            f"--env and --env-arg (or none: the dataset's are the default), or label a dataset of this env.")
    return env_kwargs


def load_labels(data: Path, env: str, env_kwargs: dict[str, Any], teacher_id: str | None = None,
                aggregate: str | None = None) -> LabelTable:
    """One teacher's distributions from a labelled dataset, after checking they were made on this
    env with these kwargs (see :func:`env_of_dataset`)."""
    from llm4marl.pipeline.label import teacher_distributions

    dataset = Dataset.open(data)
    env_of_dataset(dataset, env, env_kwargs)
    if dataset.manifest["option_vocabulary"] != list(VOCABULARY):
        raise UserError(f"the labels in {data} use another option vocabulary than this llm4marl.")
    table = teacher_distributions(dataset, teacher_id, aggregate)
    if not table:
        raise UserError(f"{data} has no labels yet: run `llm4marl label {data}`.")
    return table
