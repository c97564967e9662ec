"""Prompt templates: versioned text files, in a completion form a base model can follow.

A template file is a small header, a ``---`` line, then the body::

    name: kshot
    version: 1
    description: four short worked situations, then the situation
    reasoning_tokens: 0          # free text generated before the answer (the paper's CoT steps)
    answer_cue: Action: {        # the option's text follows this cue, closed by "}"
    answer_line: Action: {       # (reasoning templates) appended when the reasoning ran out of tokens
    ---
    $task
    Observation: $observation
    $debate
    Action: {

Placeholders: ``$task`` (the env's task in one or two sentences), ``$observation`` (the agent's text
c(s)), ``$agent`` (its number, from 1), ``$options`` (its admissible options, comma separated),
``$debate`` (in debate rounds, one line per other agent saying what it chose in the round before, in
the style of :data:`DEBATES`; empty in round 1).
The body ends where the model writes: right after the answer cue, or, with ``reasoning_tokens``,
where its reasoning starts. The sha256 of the file's bytes identifies the template in every label.

A template with ``direction: channel`` in its header is the other way round (Min et al., 2022, "Noisy
Channel Language Model Prompting"): its worked examples give the action first and then what the
agent saw, its body names the option to weigh as ``$option`` and ends with ``$observation``, and
the teacher scores how likely the observation is after each option, log P(c(s) | option), instead
of how likely each option is after the observation. Every option is then weighed on the same text,
so none wins by being short or common (the surface-form competition the direct form suffers).
"""

from __future__ import annotations

import hashlib
import re
import string
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from llm4marl.errors import UserError
from llm4marl.pipeline.options import parse
from llm4marl.pipeline.text import object_name

#: Built-in templates of no env family (``kshot-open-last``: kshot's four, the key-holder that opens its door last).
BUILTIN = ("kshot", "zeroshot", "options", "cot", "kshot-open-last")
#: Built-in templates whose worked examples are of one env family, written by hand from its task
#: sentence (prior knowledge, like the task sentence): measured better there only (README, teacher quality).
FAMILY_TEMPLATES = ("kshot-lockedhallway", "kshot-lockedhallway-8b", "kshot-blockedunlockpickup",
                    "kshot-open-last-lava")
#: ``--prompt auto`` (the default): the template measured best on an env's fresh situations, as made by
#: its registered defaults (``benchmarks/teacher_quality.py --contexts 30``, round-1 top-1 against the
#: chooser on the development collect seed 3000, confirmed on the held-out 4000; docs/results.md, "One
#: template per env"), ``kshot`` on every other env and config. Measured so far on LockedHallway,
#: BlockedUnlockPickup and LavaDoorKey (docs/results.md, "A BlockedUnlockPickup template", "LavaDoorKey: the
#: opener last", "LavaDoorKey: a key-holder in sight of lava explores").
AUTO = "auto"
MEASURED_BEST = {"LockedHallway-2Rooms-v1": "kshot-lockedhallway",    # 0.72 / 0.72 against kshot's 0.55 / 0.58
                 "LockedHallway-4Rooms-v1": "kshot-lockedhallway-8b",  # 0.70 / 0.72 against kshot's 0.50 / 0.53
                 "BlockedUnlockPickup-v1": "kshot-blockedunlockpickup",  # 0.75 / 0.70 against kshot's 0.68 / 0.62
                 "LavaDoorKey-v1": "kshot-open-last-lava"}  # 0.97 / 0.97 against kshot-open-last's 0.93 / 0.90
PLACEHOLDERS = frozenset({"task", "observation", "agent", "options", "debate", "option"})
DIRECTIONS = ("direct", "channel")
#: The terminator closing every option: "pick up" cannot take the mass of "pick up red key".
CLOSE = "}"

#: What each env family's task is, in words.
TASKS = {
    "redbluedoors": "The agents are in a room with a red door and a blue door. They must open the red door "
                    "first and then the blue door; opening the blue door first fails.",
    "lockedhallway": "The agents are in a hallway with locked rooms. A locked door opens only with the key of "
                     "its colour, and a key may lie inside another locked room. They must unlock every door.",
    "blockedunlockpickup": "A ball blocks a locked door. The agents must move the ball, pick up the key, open "
                           "the door and pick up the box behind it.",
    "doorkey": "The agent is in a room with a locked door that opens only with the key of its colour. "
               "It must open the door.",
}
LAVA_NOTE = " Stepping into lava ends the episode."


@dataclass(frozen=True)
class Template:
    name: str
    version: int
    description: str
    reasoning_tokens: int
    answer_cue: str
    answer_line: str  # written after reasoning that stopped without reaching the cue ($agent allowed)
    body: str
    sha256: str
    source: str  # "builtin:kshot" or a file path
    direction: str = "direct"  # channel: the observation is scored after each option (module doc)

    def header(self, task: str) -> str:
        """The prompt's fixed part: all before its first placeholder but ``$task`` (for the built-in
        templates the task and the worked examples), the same for every agent, situation and round."""
        cut = "\0"
        body = self.body.replace("$debate\n", "${debate}")
        text = string.Template(body).substitute(task=task, **dict.fromkeys(PLACEHOLDERS - {"task"}, cut))
        return text.split(cut, 1)[0]

    @property
    def lists_options(self) -> bool:
        return "$options" in self.body

    @property
    def channel(self) -> bool:
        return self.direction == "channel"

    def render(self, task: str, observation: str, agent: int, options: tuple[str, ...],
               debate: str = "", option: str = "") -> str:
        """The prompt; a channel template's with ``option`` as the one weighed (it ends with ``observation``)."""
        body = self.body.replace("$debate\n", "${debate}")
        return string.Template(body).substitute(
            task=task, observation=observation, agent=str(agent + 1), options=", ".join(options),
            debate=debate, option=option)


#: How a debate round tells an agent what the others chose in the round before (``label --debate``):
#: ``performs`` "Agent 2 performs open red door." (the paper's MAD: its most probable option, as an
#: act); ``plans`` "Agent 2 is going to open the red door." (the same choice, as a plan, in words);
#: ``distribution`` "Agent 2 is likely to open the red door (60 %) or explore (30 %)." (its
#: distribution: the options of at least 10 %, at most three, to the nearest 10 %); ``conflicts`` tells an
#: agent only of the agents surer of the same errand as its own (an option on an object, the same string:
#: both "open red door"), as plans, and asks it to choose among its other options (:func:`claimed`); every
#: other agent's answer of the round before stands, unasked.
DEBATES = ("performs", "plans", "distribution", "conflicts")


def plan_phrase(option: str) -> str:
    """``"open red door"`` -> ``"open the red door"``; explore and wait stay as they are."""
    o = parse(option)
    return o.verb if o.target is None else f"{o.verb} the {object_name(*o.target)}"


def debate_lines(previous: dict[int, tuple[tuple[str, ...], list[float]]], me: int, style: str = "performs") -> str:
    """The debate preface of agent ``me``: one line for every other agent j, from j's (options,
    probabilities) of the round before, in ``style`` (one of :data:`DEBATES`)."""
    if style == "conflicts":
        return _conflict_lines(previous, me)
    lines = []
    for j, (options, probs) in sorted(previous.items()):
        if j == me:
            continue
        best = options[int(max(range(len(probs)), key=lambda i: (probs[i], -i)))]
        if style == "performs":
            lines.append(f"Agent {j + 1} performs {best}.")
        elif style == "plans":
            lines.append(f"Agent {j + 1} is going to {plan_phrase(best)}.")
        elif style == "distribution":
            ranked = sorted(range(len(probs)), key=lambda i: (-probs[i], i))[:3]
            tens = {i: int(probs[i] * 10 + 0.5) for i in ranked}  # to the nearest 10 %, halves up
            parts = [f"{plan_phrase(options[i])} ({tens[i] * 10} %)" for i in ranked if tens[i] >= 1] or \
                [f"{plan_phrase(best)} ({int(probs[ranked[0]] * 100 + 0.5)} %)"]
            said = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " or " + parts[-1]
            lines.append(f"Agent {j + 1} is likely to {said}.")
        else:
            raise UserError(f"unknown --debate {style!r}; choose {', '.join(DEBATES)}.")
    return "".join(line + "\n" for line in lines)


def _favourite(options: tuple[str, ...], probs: list[float]) -> tuple[str, float]:
    """The most probable option (ties to the first listed) and its probability."""
    i = int(max(range(len(probs)), key=lambda k: (probs[k], -k)))
    return options[i], probs[i]


def _claimants(previous: dict[int, tuple[tuple[str, ...], list[float]]], me: int) -> list[int]:
    """The agents j whose favourite is ``me``'s favourite errand and who are surer of it (ties: the lower
    index keeps it, as the chooser shares errands out); none when ``me``'s favourite is explore or wait."""
    if me not in previous:
        return []
    mine, my_p = _favourite(*previous[me])
    if parse(mine).target is None:
        return []
    out = []
    for j, (options, probs) in sorted(previous.items()):
        theirs, their_p = _favourite(options, probs)
        if j != me and theirs == mine and (their_p > my_p or (their_p == my_p and j < me)):
            out.append(j)
    return out


def claimed(previous: dict[int, tuple[tuple[str, ...], list[float]]], me: int) -> tuple[str, ...]:
    """``--debate conflicts``: the errand of ``me``'s that a surer agent has claimed (empty or one option),
    which ``me`` is asked to leave to it."""
    return (_favourite(*previous[me])[0],) if _claimants(previous, me) else ()


def _conflict_lines(previous: dict[int, tuple[tuple[str, ...], list[float]]], me: int) -> str:
    """``conflicts``: a plan line for every agent that claims ``me``'s favourite errand (:func:`claimed`)."""
    lines = []
    for j in _claimants(previous, me):
        lines.append(f"Agent {j + 1} is going to {plan_phrase(_favourite(*previous[j])[0])}.\n")
    return "".join(lines)


def parse_template(text: str, source: str) -> Template:
    head, sep, body = text.partition("\n---\n")
    if not sep:
        raise UserError(f"prompt template {source} has no '---' line between its header and its body.")
    fields: dict[str, str] = {}
    for line in head.splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, colon, value = line.partition(":")
            if not colon:
                raise UserError(f"prompt template {source}: header line {line!r} is not 'key: value'.")
            fields[key.strip()] = value.split("  #")[0].strip()
    direction = fields.get("direction", "direct")
    if direction not in DIRECTIONS:
        raise UserError(f"prompt template {source}: direction {direction!r}; choose {' or '.join(DIRECTIONS)}.")
    missing = ({"name", "answer_cue"} if direction == "direct" else {"name"}) - set(fields)
    if missing:
        raise UserError(f"prompt template {source} lacks header field(s): {', '.join(sorted(missing))}.")
    found = [m.group(1) or m.group(2) for m in re.finditer(r"\$(?:(\w+)|\{(\w+)\})", body)]
    used = set(found)
    unknown = used - PLACEHOLDERS
    if unknown:
        raise UserError(f"prompt template {source} uses unknown placeholder(s) ${', $'.join(sorted(unknown))}; "
                        f"known: ${', $'.join(sorted(PLACEHOLDERS))}.")
    if "observation" not in used:
        raise UserError(f"prompt template {source} never uses $observation.")
    try:
        reasoning = int(fields.get("reasoning_tokens", "0"))
        version = int(fields.get("version", "1"))
    except ValueError as e:
        raise UserError(f"prompt template {source}: {e}") from None
    body = body.rstrip("\n")
    if direction == "channel":
        if reasoning or "option" not in used or found.count("observation") != 1 or \
                not re.search(r"\$(observation|\{observation\})$", body):
            raise UserError(f"prompt template {source}: a channel template names the option weighed as $option, "
                            "uses $observation once, at the very end of its body, and does not reason "
                            "(reasoning_tokens 0).")
    elif "option" in used:
        raise UserError(f"prompt template {source} uses $option, which only a channel template has "
                        "(header 'direction: channel').")
    elif reasoning == 0 and not body.endswith(fields["answer_cue"]):
        raise UserError(f"prompt template {source}: with reasoning_tokens 0 the body must end with its "
                        f"answer_cue {fields['answer_cue']!r}.")
    cue = fields.get("answer_cue", "")
    return Template(fields["name"], version, fields.get("description", ""), reasoning, cue,
                    fields.get("answer_line", cue), body, hashlib.sha256(text.encode()).hexdigest(), source,
                    direction)


def template_for(prompt: str | Path, env_id: str, env_kwargs: dict, env_defaults: dict) -> str | Path:
    """What ``--prompt`` names on an env: ``auto`` is :data:`MEASURED_BEST`'s template for the env
    when it is made as registered (``kshot`` otherwise); anything else is itself."""
    if str(prompt) != AUTO:
        return prompt
    as_registered = set(env_kwargs) <= set(env_defaults) and all(env_kwargs.get(k, v) == v
                                                                 for k, v in env_defaults.items())
    return MEASURED_BEST.get(env_id, "kshot") if as_registered else "kshot"


def load_template(name_or_path: str | Path) -> Template:
    """A built-in template by name (``kshot``, ``zeroshot``, ``options``, ``cot``, ``kshot-open-last``,
    ``kshot-lockedhallway``, ``kshot-lockedhallway-8b``, ``kshot-blockedunlockpickup``) or a file (``auto`` is
    resolved per env first: :func:`template_for`)."""
    if str(name_or_path) == AUTO:
        raise ValueError("--prompt auto names a template per env: resolve it with template_for first")
    if str(name_or_path) in BUILTIN + FAMILY_TEMPLATES:
        text = resources.files("llm4marl.pipeline.prompts").joinpath(f"{name_or_path}.txt").read_text()
        return parse_template(text, f"builtin:{name_or_path}")
    path = Path(name_or_path)
    if not path.is_file():
        raise UserError(f"no prompt template {name_or_path!r}: not a built-in "
                        f"({', '.join((AUTO, *BUILTIN, *FAMILY_TEMPLATES))}) nor a file.")
    return parse_template(path.read_text(), str(path))


def builtin_with_sha256(sha256: str) -> Template | None:
    """The built-in template whose bytes hash to ``sha256``, if one does: a dataset labelled with a
    template file that has since become a built-in (or with a copy of one) still names its teacher."""
    for name in BUILTIN + FAMILY_TEMPLATES:
        template = load_template(name)
        if template.sha256 == sha256:
            return template
    return None


def task_for(family: str, env_kwargs: dict) -> str:
    task = TASKS.get(family, "The agents must complete the task.")
    return task + (LAVA_NOTE if env_kwargs.get("lava") else "")


_ALIASES = ((r"\bpickup\b", "pick up"), (r"\bgoto\b", "go to"), (r"\btoggle\b", "open"),
            (r"\bthe\b", " "), (r"\ban?\b", " "))


def normalise(answer: str) -> str:
    text = answer.lower()
    for pattern, repl in _ALIASES:
        text = re.sub(pattern, repl, text)
    return " ".join(re.sub(r"[^a-z ]", " ", text).split())


def parse_reply(reply: str, cue: str, options: tuple[str, ...]) -> str | None:
    """The first admissible option in the ``{...}`` list of a reply, or None if there is none.

    ``reply`` is what the model wrote after the prompt; if the prompt did not end with the cue (a
    reasoning template) the list is the one after the last cue in the reply."""
    text = reply
    bare_cue = cue.rstrip("{").strip()
    if bare_cue and bare_cue in text:
        text = text.rsplit(bare_cue, 1)[1]
    text = text.lstrip()
    if text.startswith("{"):
        text = text[1:]
    inside = text.split(CLOSE, 1)[0]
    lookup = {normalise(o): o for o in options}
    for item in inside.split(","):
        hit = lookup.get(normalise(item))
        if hit is not None:
            return hit
    return None
