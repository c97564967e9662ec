"""The LLM teacher: Pr_LLM(k | c(s)) for every agent of a joint situation, with multi-agent debate.

Two ways to get the distribution over an agent's admissible options:

- ``score`` (default): the exact log-likelihood of each option written after the template's answer
  cue (``"pick up red key}"``: the closing brace ends the option), normalised over the options with a
  softmax; optionally per token (``length_norm``) and averaged over ``order_average`` rotations of
  the listed options (cancels the position bias of templates that list them). A template with
  reasoning (the paper's CoT) first generates its reasoning greedily, then scores the options.
- ``sample`` (the paper's and LLM4Teach's way): ``samples`` replies at ``temperature``; each is
  parsed for its ``{...}`` action list and the first admissible option counts; an invalid reply is
  asked again up to ``max_retries`` times (bounded); frequencies are the probabilities. A situation
  with no valid reply at all falls back to uniform and is marked invalid.

Score mode is deterministic, so an (agent, text, options, debate) prompt already answered is never
asked again: its answer is reused (``remember`` primes the teacher with what a dataset already holds).
Many joint situations share one agent's view (RedBlueDoors-6x6: 218 round-1 rows, 24 distinct
prompts), so this cuts the calls several times over without changing a label. Sample mode seeds its
replies per situation and always asks.

Situations are labelled round by round (:func:`label_in_rounds`): a round's prompts of many
situations can be answered at once, which is how ``label --ray`` spreads them over workers with one
memory of answers; one situation at a time is the in-process path. Labels and transcripts are the
same either way.

Debate: in round r > 1 agent i's prompt carries a line for every other agent j saying what j chose in
round r - 1: "Agent j performs X." (``debate = "performs"``, the paper's MAD: X is j's most probable
option), "Agent j is going to X." (``plans``: the same choice as a plan) or "Agent j is likely to X
(60 %) or Y (30 %)." (``distribution``: j's distribution, not only its argmax); ``conflicts`` asks
again only the less sure of two agents whose favourite is the same errand, told the other's plan and
over its other options (the claimed one gets probability 0 in its label); every other agent's answer
of the round before stands, unasked. Every round is
kept; ``aggregate`` (last | mean) says which distribution the teacher is (the mean over rounds is
the voting baseline debate must beat).
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from llm4marl.errors import UserError
from llm4marl.pipeline.backends import Backend, Scores
from llm4marl.pipeline.prompt import CLOSE, DEBATES, Template, claimed, debate_lines, parse_reply

MODES = ("score", "sample")
AGGREGATES = ("last", "mean", "first")  # first: round 1 alone, i.e. the same teacher without debate
CALIBRATIONS = ("none", "na", "premise")
#: TeacherSpec fields added after labels were published, with the value they had implicitly before
LATER_SETTINGS: dict[str, Any] = {"batch_options": False, "calibrate": "none", "debate": "performs"}


@dataclass(frozen=True)
class TeacherSpec:
    """Everything that determines a label. Its hash, ``teacher_id``, keys the label store."""

    model: str                   # model file name (or served model id)
    model_sha256: str
    prompt: str                  # template name
    prompt_sha256: str
    mode: str = "score"          # score | sample
    rounds: int = 2              # debate rounds; 1 = no debate
    length_norm: bool = False    # score: mean log-probability per token instead of the sum
    order_average: int = 1       # score: rotations of the listed options averaged over
    samples: int = 10            # sample: replies per (agent, round) (LLM4Teach: 10)
    temperature: float = 1.0     # sample: sampling temperature
    max_retries: int = 3         # sample: extra asks after an invalid reply, per sample
    max_tokens: int = 16         # sample: tokens per reply after the prompt (plus reasoning)
    seed: int = 0
    batch_options: bool = False  # score: a prompt's options decoded side by side (LlamaCppBackend)
    calibrate: str = "none"      # score: none | na | premise (content-free input; see Teacher._content_free)
    debate: str = "performs"     # how round r tells an agent the others' round r - 1: performs | plans |
    #                              distribution | conflicts

    @property
    def teacher_id(self) -> str:
        fields = asdict(self)
        for name, default in LATER_SETTINGS.items():  # settings added later hash only when set: old ids stay valid
            if fields[name] == default:
                del fields[name]
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]

    def check(self) -> None:
        if self.mode not in MODES:
            raise UserError(f"unknown --mode {self.mode!r}; choose score or sample.")
        if self.rounds < 1:
            raise UserError(f"--rounds must be at least 1, got {self.rounds}.")
        if self.mode == "sample" and (self.samples < 1 or self.max_retries < 0):
            raise UserError("--samples must be at least 1 and --max-retries at least 0.")
        if self.order_average < 1:
            raise UserError("--order-average must be at least 1.")
        if self.batch_options and self.mode != "score":
            raise UserError("--batch-options is a setting of score mode; drop it with --mode sample.")
        if self.calibrate not in CALIBRATIONS:
            raise UserError(f"unknown --calibrate {self.calibrate!r}; choose {', '.join(CALIBRATIONS)}.")
        if self.debate not in DEBATES:
            raise UserError(f"unknown --debate {self.debate!r}; choose {', '.join(DEBATES)}.")
        if self.calibrate != "none" and self.mode != "score":
            raise UserError("--calibrate is a setting of score mode; drop it with --mode sample.")


@dataclass
class Call:
    """One LLM call, as stored in transcripts/."""

    agent: int
    round: int
    prompt: str
    response: str
    option_scores: list[float] | None
    prompt_tokens: int
    completion_tokens: int
    latency_s: float
    seed: int
    parsed: str | None = None


@dataclass
class AgentLabel:
    agent: int
    round: int
    options: tuple[str, ...]
    probs: list[float]
    valid: bool = True

    @property
    def choice(self) -> str:
        return self.options[int(np.argmax(self.probs))]


@dataclass(frozen=True)
class Ask:
    """One (agent, round) prompt of a joint situation: what the LLM is asked."""

    context_id: str
    agent: int
    round: int
    text: str
    options: tuple[str, ...]
    debate: str  # the other agents' round r - 1 choices ("" in round 1)


@dataclass
class Answer:
    probs: list[float]
    valid: bool
    calls: list[Call]


AnswerKey = tuple[Any, ...]


def answer_key(spec: TeacherSpec, ask: Ask) -> AnswerKey:
    """Asks with the same key have the same answer: in score mode the prompt (deterministic), in
    sample mode the situation's own (agent, round) (its replies are seeded per situation)."""
    if spec.mode == "score":
        return (ask.agent, ask.text, ask.options, ask.debate)
    return (ask.context_id, ask.agent, ask.round)


@dataclass
class ContextLabel:
    context_id: str
    labels: list[AgentLabel] = field(default_factory=list)
    calls: list[Call] = field(default_factory=list)
    reused: int = 0  # (agent, round) answers taken from an identical prompt asked before

    @property
    def valid(self) -> bool:
        return all(label.valid for label in self.labels)


def softmax(scores: np.ndarray) -> np.ndarray:
    z = scores - scores.max()
    p = np.exp(z)
    return p / p.sum()


def call_seed(seed: int, context_id: str, agent: int, round_: int, k: int) -> int:
    """A seed per sample, independent of the order contexts are labelled in (shards, resumes)."""
    digest = hashlib.sha256(f"{seed}:{context_id}:{agent}:{round_}:{k}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def aggregate(rounds: list[list[float]], how: str) -> list[float]:
    """The teacher's distribution from the per-round ones: the last round, their mean, or the first
    (round 1 never sees the other agents' choices, so it is exactly the teacher without debate)."""
    if how == "last":
        return list(rounds[-1])
    if how == "first":
        return list(rounds[0])
    if how == "mean":
        return list(np.mean(np.asarray(rounds, dtype=np.float64), axis=0))
    raise UserError(f"unknown --aggregate {how!r}; choose last, mean or first.")


class Teacher:
    def __init__(self, backend: Backend, template: Template, spec: TeacherSpec, task: str) -> None:
        spec.check()
        if spec.mode == "score" and not backend.can_score:
            raise UserError(f"score mode needs log-probabilities, which {backend.name} (an HTTP backend) does not "
                            "return; use --mode sample.")
        self.backend, self.template, self.spec, self.task = backend, template, spec, task
        self.header = template.header(task)  # what every prompt starts with: the backend may keep it cached
        if spec.calibrate != "none" and template.reasoning_tokens:
            raise UserError(f"--calibrate needs a template without reasoning; {template.name} reasons first "
                            "(its content-free prompt would need reasoning of its own).")
        if template.channel and (spec.mode != "score" or spec.calibrate != "none"):
            raise UserError(f"{template.name} is a channel template: it scores the observation after each option, "
                            "so it needs --mode score and no --calibrate (it weighs no option's prior to begin with).")
        self._answers: dict[AnswerKey, list[float]] = {}
        self._calibration: dict[tuple[int, tuple[str, ...], str], np.ndarray] = {}
        self._priors: dict[tuple[int, tuple[str, ...], str], Scores] = {}

    def remember(self, agent: int, text: str, options: tuple[str, ...], debate: str, probs: list[float]) -> None:
        """Score mode: the answer to the prompt of (agent, text, options, debate) is ``probs``."""
        if self.spec.mode == "score":
            self._answers[answer_key(self.spec, Ask("", agent, 0, text, tuple(options), debate))] = list(probs)

    def prompt(self, observation: str, agent: int, options: tuple[str, ...], debate: str) -> str:
        """The prompt (a channel template's: the longest of them, with the longest option)."""
        option = max(options, key=len) if self.template.channel else ""
        return self.template.render(self.task, observation, agent, options, debate, option)

    # -- one (agent, round) -------------------------------------------------------------------------
    def _score(self, context_id: str, agent: int, round_: int, observation: str,
               options: tuple[str, ...], debate: str, calls: list[Call]) -> list[float]:
        spec, template = self.spec, self.template
        rotations = spec.order_average if template.lists_options else 1
        total = np.zeros(len(options))
        for r in range(min(rotations, len(options))):
            order = options[r:] + options[:r]
            if template.channel:
                values, prompt, scores = self._channel(agent, order, observation, debate)
                probs = softmax(values)
                total += np.asarray([dict(zip(order, probs, strict=True))[o] for o in options])
                calls.append(Call(agent, round_, prompt, "", [float(v) for v in values], scores.prompt_tokens, 0,
                                  scores.seconds, 0))
                continue
            prompt = self.prompt(observation, agent, order, debate)
            reasoning, n_reason, seconds = "", 0, 0.0
            if template.reasoning_tokens:
                gen = self.backend.generate(prompt, template.reasoning_tokens, 0.0, [0],
                                            [template.answer_cue])[0]
                reasoning, n_reason, seconds = gen.text, gen.completion_tokens, gen.seconds
                prompt += reasoning + template.answer_cue if gen.stopped else \
                    reasoning.rstrip() + "\n" + template.answer_line.replace("$agent", str(agent + 1))
            scores = self._backend_score(prompt, [o + CLOSE for o in order])
            values = self._values(scores)
            if spec.calibrate != "none":
                values = values - self._content_free(agent, order, debate)
            probs = softmax(values)
            back = {o: p for o, p in zip(order, probs, strict=True)}
            total += np.asarray([back[o] for o in options])
            calls.append(Call(agent, round_, prompt, reasoning, [float(v) for v in scores.logprobs],
                              scores.prompt_tokens, n_reason, seconds + scores.seconds, 0))
        return list(total / total.sum())

    def _backend_score(self, prefix: str, continuations: list[str]) -> Scores:
        return self.backend.score(prefix, continuations, batch_options=self.spec.batch_options, header=self.header)

    def _values(self, scores: Scores) -> np.ndarray:
        values = np.asarray(scores.logprobs, dtype=np.float64)
        if self.spec.length_norm:
            values = values / np.asarray(scores.lengths, dtype=np.float64)
        return values

    def _content_free(self, agent: int, order: tuple[str, ...], debate: str) -> np.ndarray:
        """Calibration: the option values of the same prompt with a content-free observation,
        scored once per (agent, options, debate) and remembered. Subtracted from the values before
        the softmax, they make Holtzman et al.'s domain-conditional PMI, log P(option | prompt) -
        log P(option | content-free prompt); over a softmax of the options that is Zhao et al.'s
        contextual calibration too (dividing by the content-free probabilities differs only by a
        constant), so the two differ by their content-free input alone: ``na`` the observation
        "N/A" (Zhao's), ``premise`` the observation's first sentence, "You are agent i." (who is
        asked, nothing of what it sees: the domain premise)."""
        key = (agent, order, debate)
        if key not in self._calibration:
            observation = "N/A" if self.spec.calibrate == "na" else f"You are agent {agent + 1}."
            prompt = self.prompt(observation, agent, order, debate)
            scores = self._backend_score(prompt, [o + CLOSE for o in order])
            self._calibration[key] = self._values(scores)
        return self._calibration[key]

    def _channel(self, agent: int, order: tuple[str, ...], observation: str, debate: str
                 ) -> tuple[np.ndarray, str, Scores]:
        """A channel template's option values: log P(observation | the prompt up to it, with option k),
        the log-likelihood of the prompt with the observation less that of the prompt without it (the
        latter does not depend on the observation, so it is scored once per (agent, options, debate)
        and remembered). With ``length_norm``, per token of the observation. Returns the values, the
        prompt of the first option (for the transcript) and the scoring of this observation."""
        heads = [self.template.render(self.task, observation, agent, order, debate, o)[: -len(observation)]
                 for o in order]
        cut = self.template.render(self.task, observation, agent, order, debate, "\0").index("\0")
        common = heads[0][:cut]  # the prompt before the option: the same for every option
        joint = self._backend_score(common, [h[len(common):] + observation for h in heads])
        key = (agent, order, debate)
        if key not in self._priors:  # ends before the space that runs into the observation's first word
            self._priors[key] = self._backend_score(common, [h[len(common):].rstrip() for h in heads])
        prior = self._priors[key]
        values = np.asarray(joint.logprobs, dtype=np.float64) - np.asarray(prior.logprobs, dtype=np.float64)
        if self.spec.length_norm:
            values = values / np.maximum(np.asarray(joint.lengths) - np.asarray(prior.lengths), 1)
        return values, heads[0] + observation, joint

    def _sample(self, context_id: str, agent: int, round_: int, observation: str,
                options: tuple[str, ...], debate: str, calls: list[Call]) -> tuple[list[float], bool]:
        spec, template = self.spec, self.template
        prompt = self.prompt(observation, agent, options, debate)
        max_tokens = spec.max_tokens + template.reasoning_tokens
        votes: Counter[str] = Counter()
        pending = list(range(spec.samples))
        for attempt in range(spec.max_retries + 1):
            if not pending:
                break
            seeds = [call_seed(spec.seed, context_id, agent, round_, k + attempt * spec.samples) for k in pending]
            replies = self.backend.generate(prompt, max_tokens, spec.temperature, seeds, [CLOSE, "\n\n"])
            still = []
            for k, seed, reply in zip(pending, seeds, replies, strict=True):
                choice = parse_reply(reply.text, template.answer_cue, options)
                calls.append(Call(agent, round_, prompt, reply.text, None, reply.prompt_tokens,
                                  reply.completion_tokens, reply.seconds, seed, choice))
                if choice is None:
                    still.append(k)
                else:
                    votes[choice] += 1
            pending = still
        if not votes:
            return [1.0 / len(options)] * len(options), False
        n = sum(votes.values())
        return [votes[o] / n for o in options], True

    # -- one ask, a joint situation -------------------------------------------------------------------
    def answer(self, ask: Ask) -> Answer:
        """Ask the LLM one (agent, round) prompt (no memory: see :func:`label_in_rounds`)."""
        calls: list[Call] = []
        if self.spec.mode == "score":
            probs = self._score(ask.context_id, ask.agent, ask.round, ask.text, ask.options, ask.debate, calls)
            return Answer(probs, True, calls)
        probs, valid = self._sample(ask.context_id, ask.agent, ask.round, ask.text, ask.options, ask.debate, calls)
        return Answer(probs, valid, calls)

    def label(self, context_id: str, texts: list[str], options: list[tuple[str, ...]]) -> ContextLabel:
        """All agents, all rounds, of one joint situation."""
        return label_in_rounds(self.spec, [(context_id, texts, options)],
                               lambda asks: [self.answer(a) for a in asks], self._answers)[0]


def label_in_rounds(spec: TeacherSpec, items: Sequence[tuple[str, list[str], list[tuple[str, ...]]]],
                    answer_all: Callable[[list[Ask]], list[Answer]],
                    memory: dict[AnswerKey, list[float]]) -> list[ContextLabel]:
    """Label joint situations ``(context_id, texts, options)`` round by round: in each round every
    (situation, agent) prompt is built from the situation's previous round, and the distinct ones
    that ``memory`` (score mode: answers by prompt, filled here) does not hold go to ``answer_all``
    at once. An answer's calls belong to the first situation, in order, that asked it; the others
    count it as reused, as when situations are labelled one after another with one memory."""
    outs = [ContextLabel(cid) for cid, _, _ in items]
    previous: list[dict[int, tuple[tuple[str, ...], list[float]]]] = [{} for _ in items]  # agent -> round r - 1
    for round_ in range(1, spec.rounds + 1):
        asks = [[debate_ask(spec, cid, agent, round_, text, tuple(opts), previous[i])
                 for agent, (text, opts) in enumerate(zip(texts, options, strict=True))]
                for i, (cid, texts, options) in enumerate(items)]
        todo: dict[AnswerKey, Ask] = {}
        for row in asks:
            for ask in row:
                if _stands(spec, ask):
                    continue
                key = answer_key(spec, ask)
                if key not in memory and key not in todo:
                    todo[key] = ask
        fresh = dict(zip(todo, answer_all(list(todo.values())), strict=True))
        for i, row in enumerate(asks):
            current: dict[int, tuple[tuple[str, ...], list[float]]] = {}
            for ask in row:
                options = tuple(items[i][2][ask.agent])
                if _stands(spec, ask):  # nothing to tell it: its answer of the round before stands
                    probs = previous[i][ask.agent][1]
                    outs[i].labels.append(AgentLabel(ask.agent, round_, options, list(probs),
                                                     _valid(outs[i], ask.agent, round_ - 1)))
                    outs[i].reused += 1
                    current[ask.agent] = (options, probs)
                    continue
                key = answer_key(spec, ask)
                got = fresh.pop(key, None)  # popped: only its first asker gets the calls
                if got is not None:
                    probs, valid = got.probs, got.valid
                    outs[i].calls.extend(got.calls)
                    if spec.mode == "score":
                        memory[key] = probs
                else:
                    probs, valid = memory[key], True
                    outs[i].reused += 1
                if ask.options != options:  # conflicts: the errand left to a surer agent gets 0
                    said = dict(zip(ask.options, probs, strict=True))
                    probs = [said.get(o, 0.0) for o in options]
                label = AgentLabel(ask.agent, round_, options, probs, valid)
                outs[i].labels.append(label)
                current[ask.agent] = (options, probs)
            previous[i] = current
    return outs


def debate_ask(spec: TeacherSpec, context_id: str, agent: int, round_: int, text: str, options: tuple[str, ...],
               previous: dict[int, tuple[tuple[str, ...], list[float]]]) -> Ask:
    """Agent ``agent``'s ask in ``round_``, from every agent's (options, probabilities) of the round
    before. With ``--debate conflicts`` an agent whose favourite errand a surer agent claims is asked
    over its other options; one with nothing to be told gets no debate lines (its answer stands)."""
    if round_ == 1:
        return Ask(context_id, agent, round_, text, options, "")
    if spec.debate == "conflicts":
        taken = claimed(previous, agent)
        left = tuple(o for o in options if o not in taken)
        if not taken or not left:
            return Ask(context_id, agent, round_, text, options, "")
        return Ask(context_id, agent, round_, text, left, debate_lines(previous, agent, spec.debate))
    return Ask(context_id, agent, round_, text, options, debate_lines(previous, agent, spec.debate))


def _stands(spec: TeacherSpec, ask: Ask) -> bool:
    """``--debate conflicts``: a debate round's ask with nothing to tell the agent is not asked."""
    return spec.debate == "conflicts" and ask.round > 1 and not ask.debate


def _valid(out: ContextLabel, agent: int, round_: int) -> bool:
    return next(label.valid for label in out.labels if label.agent == agent and label.round == round_)


def spec_dict(spec: TeacherSpec) -> dict[str, Any]:
    return {**asdict(spec), "teacher_id": spec.teacher_id}
