"""Game ideas for the code-generation generator (thesis §6.3.1): concept pools and four strategies.

An idea is a short, concrete game concept: what is combined (genres, mechanics, a theme and a
twist, or one experimental concept), the objects on screen, how it is won and lost, and a few
numbers (grid size, lives, target score, speed), so that a brief written from it has something
definite to implement. Four strategies cover the space as the thesis's do:

- ``genre-blend``: three distinct genres combined;
- ``mechanical``: four individual mechanics assembled;
- ``thematic``: a visual theme paired with a core mechanic and a twist (sometimes a mashup);
- ``experimental``: one unusual concept on its own.

`sample_ideas` draws them reproducibly from a seed alone and drops exact duplicates by the hash
of the normalised text (`idea_hash`), so two ideas that differ only in case, spacing or
punctuation count once while real variations stay.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

STRATEGIES = ("genre-blend", "mechanical", "thematic", "experimental")

GENRES = (
    "platformer", "top-down shooter", "maze chase", "falling-block puzzle", "breakout",
    "racing", "rhythm", "tower defence", "roguelike", "sokoban-style pusher", "snake",
    "fishing", "stealth", "sports", "pinball", "match-three", "lander", "gardening",
    "delivery", "dungeon crawler", "tile-flipping puzzle", "endless runner", "survival",
    "farming", "bullet hell", "shepherding", "mining", "card-matching", "trading",
    "sliding puzzle", "artillery", "memory", "bomberman-like", "frogger-like crossing",
    "paint-the-floor", "escort", "asteroid field", "whack-a-mole", "sorting", "juggling",
)

MECHANICS = (
    "gravity that flips on button A", "wrap-around screen edges", "a dash on button B",
    "pushable crates", "keys that open coloured doors", "a shrinking safe zone",
    "enemies that patrol fixed paths", "enemies that chase the player", "collectible coins",
    "a fuel gauge that drains while moving", "teleport pads in pairs", "conveyor belts",
    "slippery ice tiles", "one-way gates", "a timer that resets on each pickup",
    "projectiles fired with button A", "a shield held with button B", "falling hazards",
    "rising water or lava", "switches that toggle walls", "a combo multiplier",
    "a health bar with regeneration", "limited ammunition", "momentum and friction",
    "bouncing balls", "objects that split when hit", "a light radius around the player",
    "tiles that crumble after being stepped on", "magnets that pull metal objects",
    "a trailing tail that grows", "stacking blocks", "moving platforms", "wind gusts",
    "a rotating board", "colour matching", "a charge-up shot held on button A",
    "spawners that must be destroyed", "a score that decays over time", "checkpoints",
    "a ghost replay of the last life", "portals on the screen edges", "day-night cycles",
)

THEMES = (
    "deep sea", "outer space", "haunted house", "candy factory", "medieval castle",
    "neon city", "jungle temple", "arctic research base", "volcano", "beehive",
    "circuit board", "library at night", "desert caravan", "toy box", "cloud kingdom",
    "underground mine", "coral reef", "greenhouse", "clockwork tower", "pirate harbour",
    "microscopic cell", "train yard", "bakery", "art gallery", "post office",
    "subway tunnels", "ant colony", "snow globe", "laboratory", "ancient observatory",
    "kitchen", "graveyard", "radio tower", "lighthouse", "frozen lake",
)

TWISTS = (
    "the controls swap every 100 steps", "the player is invisible except when standing still",
    "every pickup makes the player slower", "the screen scrolls on its own",
    "enemies copy the player's last move", "score points are lost when standing still",
    "walls move one cell each second", "the goal moves away from the player",
    "the level mirrors itself halfway through", "two characters move with one input",
    "colours shift and only one colour is solid", "gravity points toward the nearest wall",
    "the player shrinks with each hit", "time runs only while the player moves",
    "the exit only opens after all enemies sleep", "picked-up items follow in a chain",
    "the map is revealed only where the player has been", "every third step is ignored",
    "hazards become safe when button B is held", "lives are shared with an ally",
    "collected coins become obstacles", "the board rotates a quarter turn after each goal",
    "the player bounces off every wall", "an enemy grows when it eats pickups",
    "the level resets its layout after each score", "sound-free rhythm cues flash on screen",
    "button A undoes the last move once per life", "the floor falls away from the left",
    "the player can only turn right", "every enemy defeated speeds up the rest",
)

MASHUPS = (
    "chess meets snake", "golf meets dungeon crawling", "tetris meets farming",
    "pong meets gardening", "racing meets sokoban", "fishing meets bullet hell",
    "minesweeper meets platforming", "breakout meets tower defence", "pac-man meets painting",
    "rhythm meets mining", "billiards meets stealth", "frogger meets sorting",
    "asteroids meets shepherding", "match-three meets racing", "lander meets delivery",
    "juggling meets maze chase", "whack-a-mole meets memory", "bomberman meets gardening",
)

EXPERIMENTAL = (
    "a game whose only object is a single pixel that must be kept on a moving line",
    "a game where the player draws walls and the ball finds its own way",
    "a game played on a 4x4 grid where each move rotates one row",
    "a game where the player is the maze and the ball must be guided out",
    "a game where the score is the length of a continuous unbroken path",
    "a game of balancing a stack of blocks on a tilting beam",
    "a game where colours mix when two blobs touch and targets need exact colours",
    "a game where the player herds a flock with light alone",
    "a game where each life leaves a permanent wall where it ended",
    "a game where the player controls the weather over a field of crops",
    "a game where the only action is choosing when to switch lanes",
    "a game where shadows are solid and objects are not",
    "a game where the player steers a growing crystal",
    "a game where the board is a clock face and pieces move with the hands",
    "a game where the player trades places with the nearest enemy on button A",
    "a game of catching falling letters in the right order",
    "a game where the screen is split and both halves must be solved at once",
    "a game where sound waves are drawn as rings that push objects",
    "a game of steering a river's flow with movable rocks",
    "a game where every action costs points and idling earns them slowly",
    "a game where the player is a cursor that repaints a faded picture",
    "a game where the exit is wherever the player has never stood",
    "a game where gravity wells are placed with button A and the ball orbits them",
    "a game of stacking falling tiles to keep a thermometer in range",
    "a game where the player mirrors an enemy across the centre line",
    "a game where the level is a single line and the player moves in one dimension",
)

OBJECTS = (
    "enemies", "walls", "pickups", "hazards", "goal tiles", "projectiles", "crates",
    "switches", "doors", "platforms", "keys", "clocks",
)
WIN_CONDITIONS = (
    "reach the target score", "reach the exit", "collect every pickup",
    "survive until the step limit", "clear every enemy", "fill the board's target cells",
)
LOSS_CONDITIONS = (
    "lose all lives", "touch a hazard", "run out of time", "run out of fuel",
    "let an item reach the bottom", "get trapped with no move left",
)
GRID_SIZES = (8, 10, 12, 14, 16, 21)

_MAX_DRAWS_PER_IDEA = 50
_MAX_IDEAS = 1_000_000


@dataclass(frozen=True)
class Idea:
    """One game concept: its strategy, the pool entries it combines, numbers, and its text."""

    index: int
    strategy: str
    text: str
    parts: dict[str, Any] = field(default_factory=dict)

    @property
    def hash(self) -> str:
        """The sha256 of the normalised text (`idea_hash`), what deduplication compares."""
        return idea_hash(self.text)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable record (text, strategy, parts, hash)."""
        return {**asdict(self), "hash": self.hash}


def normalise(text: str) -> str:
    """``text`` lower-cased, punctuation dropped and whitespace collapsed to single spaces."""
    text = re.sub(r"[^\w\s]", " ", text.lower())
    return " ".join(text.split())


def idea_hash(text: str) -> str:
    """The sha256 hex digest of `normalise`'d ``text``: equal for exact duplicates only."""
    return hashlib.sha256(normalise(text).encode()).hexdigest()


def _pick(rng: np.random.Generator, pool: tuple[Any, ...], k: int = 1) -> list[Any]:
    return [pool[i] for i in rng.choice(len(pool), size=k, replace=False)]


def _numbers(rng: np.random.Generator) -> dict[str, int]:
    return {
        "grid": int(_pick(rng, GRID_SIZES)[0]),
        "lives": int(rng.integers(1, 4)),
        "target_score": int(rng.integers(2, 21)) * 5,
        "speed": int(rng.integers(1, 5)),
        "objects": int(rng.integers(2, 9)),
    }


def _concrete(rng: np.random.Generator) -> tuple[dict[str, Any], str]:
    """Objects, win and loss conditions and numbers for one idea, and their sentence."""
    objects = _pick(rng, OBJECTS, 3)
    win, loss = _pick(rng, WIN_CONDITIONS)[0], _pick(rng, LOSS_CONDITIONS)[0]
    n = _numbers(rng)
    parts = {"objects": objects, "win": win, "loss": loss, **n}
    goal = f"reach a score of {n['target_score']}" if win == "reach the target score" else win
    sentence = (f"On a {n['grid']}x{n['grid']} grid; objects: {', '.join(objects)} "
                f"({n['objects']} of them at the start); speed {n['speed']}; "
                f"{n['lives']} {'life' if n['lives'] == 1 else 'lives'}. "
                f"Win: {goal}. Lose: {loss}.")
    return parts, sentence


def make_idea(index: int, strategy: str, rng: np.random.Generator) -> Idea:
    """One idea of ``strategy`` drawn from ``rng`` alone."""
    if strategy == "genre-blend":
        genres = _pick(rng, GENRES, 3)
        parts: dict[str, Any] = {"genres": genres}
        head = f"A blend of {genres[0]}, {genres[1]} and {genres[2]}."
    elif strategy == "mechanical":
        mechanics = _pick(rng, MECHANICS, 4)
        parts = {"mechanics": mechanics}
        head = f"A game built from {', '.join(mechanics[:3])} and {mechanics[3]}."
    elif strategy == "thematic":
        theme, mechanic, twist = (_pick(rng, THEMES)[0], _pick(rng, MECHANICS)[0],
                                  _pick(rng, TWISTS)[0])
        parts = {"theme": theme, "mechanic": mechanic, "twist": twist}
        head = f"A {theme} game with {mechanic}; the twist: {twist}."
        if rng.random() < 0.25:
            parts["mashup"] = _pick(rng, MASHUPS)[0]
            head += f" In the spirit of {parts['mashup']}."
    elif strategy == "experimental":
        parts = {"concept": _pick(rng, EXPERIMENTAL)[0]}
        head = parts["concept"][0].upper() + parts["concept"][1:] + "."
    else:
        raise ValueError(f"strategy {strategy!r}: not one of {', '.join(STRATEGIES)}")
    concrete, sentence = _concrete(rng)
    return Idea(index=index, strategy=strategy, text=f"{head} {sentence}",
                parts={**parts, **concrete})


def sample_ideas(count: int, seed: int,
                 strategies: tuple[str, ...] = STRATEGIES) -> list[Idea]:
    """``count`` distinct ideas, the strategies taken in turn, reproducible from ``seed``.

    A draw whose normalised text hashes like an earlier idea's is dropped and drawn again; a
    pool too small for ``count`` distinct ideas raises ValueError naming the count.
    """
    if not isinstance(count, int) or isinstance(count, bool) or not 0 <= count <= _MAX_IDEAS:
        raise ValueError(f"count {count!r}: must be an integer in [0, {_MAX_IDEAS}]")
    unknown = [s for s in strategies if s not in STRATEGIES]
    if unknown or not strategies:
        raise ValueError(f"strategies {list(strategies)!r}: each must be one of "
                         f"{', '.join(STRATEGIES)}")
    rng = np.random.default_rng(seed)
    seen: set[str] = set()
    ideas: list[Idea] = []
    draws = 0
    while len(ideas) < count:
        draws += 1
        if draws > _MAX_DRAWS_PER_IDEA * max(count, 1):
            raise ValueError(f"count {count}: the pools gave only {len(ideas)} distinct ideas "
                             f"in {draws - 1} draws")
        strategy = strategies[len(ideas) % len(strategies)]
        idea = make_idea(len(ideas), strategy, rng)
        if idea.hash in seen:
            continue
        seen.add(idea.hash)
        ideas.append(idea)
    return ideas
