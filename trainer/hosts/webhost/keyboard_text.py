"""Text to boot-keyboard reports on a US layout, built with the device's report builders.

Each character is one key press (with Left Shift held in the same report where the layout
needs it) followed by the all-up report, as a person types. Names in angle brackets are
single keys: ``<Enter>``, ``<Backspace>``, ``<Tab>``, ``<Escape>``, ``<Space>``.
"""

from __future__ import annotations

from device.hid.reports import KeyboardReport

LEFT_SHIFT = 0x02  # modifier bit 1 = usage 0xE1
NAMED_KEYS = {"<Enter>": 0x28, "<Escape>": 0x29, "<Backspace>": 0x2A, "<Tab>": 0x2B,
              "<Space>": 0x2C}
_UNSHIFTED = {" ": 0x2C, "-": 0x2D, "=": 0x2E, "[": 0x2F, "]": 0x30, "\\": 0x31, ";": 0x33,
              "'": 0x34, "`": 0x35, ",": 0x36, ".": 0x37, "/": 0x38, "\n": 0x28, "\t": 0x2B}
_SHIFTED = {"_": 0x2D, "+": 0x2E, "{": 0x2F, "}": 0x30, "|": 0x31, ":": 0x33, '"': 0x34,
            "~": 0x35, "<": 0x36, ">": 0x37, "?": 0x38, "!": 0x1E, "@": 0x1F, "#": 0x20,
            "$": 0x21, "%": 0x22, "^": 0x23, "&": 0x24, "*": 0x25, "(": 0x26, ")": 0x27}


def char_usage(ch: str) -> tuple[int, int]:
    """(modifiers, usage) that type ``ch`` on a US layout; ValueError for anything else."""
    if "a" <= ch <= "z":
        return 0, 0x04 + ord(ch) - ord("a")
    if "A" <= ch <= "Z":
        return LEFT_SHIFT, 0x04 + ord(ch) - ord("A")
    if "1" <= ch <= "9":
        return 0, 0x1E + ord(ch) - ord("1")
    if ch == "0":
        return 0, 0x27
    if ch in _UNSHIFTED:
        return 0, _UNSHIFTED[ch]
    if ch in _SHIFTED:
        return LEFT_SHIFT, _SHIFTED[ch]
    raise ValueError(f"text: character {ch!r} has no key on the US layout (printable ASCII, "
                     "tab and newline only)")


def text_reports(text: str) -> list[KeyboardReport]:
    """Reports that type ``text`` (or press one named key such as ``<Enter>``)."""
    if text in NAMED_KEYS:
        return [KeyboardReport(keys=(NAMED_KEYS[text],)), KeyboardReport()]
    out: list[KeyboardReport] = []
    for ch in text:
        mods, usage = char_usage(ch)
        out += [KeyboardReport(modifiers=mods, keys=(usage,)), KeyboardReport()]
    return out
