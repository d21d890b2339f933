"""Hostile JSON for tests: crafted documents every reader must refuse in one line, and a hypothesis
strategy that makes more of them (and of well-formed JSON of the wrong shape)."""

from __future__ import annotations

import json

from hypothesis import strategies as st

DEEP = 200_000

# Documents that are not JSON gptdriver can read, whatever the file: name -> bytes.
MALFORMED_DOCUMENTS: dict[str, bytes] = {
    "arrays nested 200,000 deep": b"[" * DEEP + b"]" * DEEP,
    "objects nested 100,000 deep": b'{"a":' * (DEEP // 2) + b"1" + b"}" * (DEEP // 2),
    "arrays nested 65 deep": b"[" * 65 + b"]" * 65,
    "a 5,000-digit integer": b"1" * 5000,
    "a 400-digit integer in a list": b"[" + b"9" * 400 + b"]",
    "a 400-digit float": b"[" + b"9" * 400 + b".5]",
    "1e400": b"[1e400]",
    "-1e400": b'{"x": -1e400}',
    "NaN": b"[NaN]",
    "Infinity": b'{"x": Infinity}',
    "-Infinity": b"-Infinity",
    "invalid UTF-8": b'{"token": "\xff\xfe"}',
    "a UTF-8 byte order mark": b'\xef\xbb\xbf{"a": 1}',
    "empty": b"",
    "only whitespace": b"  \n\t ",
    "truncated": b'{"token": "a", "trajectory": [[1, 2',
    "trailing garbage": b'{"a": 1} x',
    "a bare word": b"hello",
    "single quotes": b"{'a': 1}",
    "a control character in a string": b'{"a": "\x01"}',
    "a trailing comma": b'{"a": [1, 2,]}',
}

# Well-formed JSON that no gptdriver file is at the top level.
WRONG_TOP_LEVEL: dict[str, bytes] = {
    "null": b"null",
    "true": b"true",
    "a number": b"3",
    "a string": b'"x"',
    "a list of numbers": b"[1, 2]",
}


def _json_values(leaves):
    return st.recursive(
        leaves,
        lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
        max_leaves=20,
    )


# Numbers no reader may take as coordinates or counts: booleans, huge, non-finite, numeric strings.
_NASTY_NUMBERS = st.one_of(
    st.booleans(),
    st.integers(min_value=10**29, max_value=10**40) | st.integers(min_value=-(10**40), max_value=-(10**29)),
    st.floats(allow_nan=False, allow_infinity=False, min_value=1e5)
    | st.floats(max_value=-1e5, allow_nan=False, allow_infinity=False),
    st.sampled_from(["1.0", "nan", "", "0x10"]),
    st.none(),
)


@st.composite
def hostile_json(draw) -> bytes:
    """Bytes a hostile or unlucky user might hand a JSON reader: deep nesting, long integers,
    non-finite numbers, broken UTF-8, cut-off text, or valid JSON of random shape with nasty numbers."""
    kind = draw(st.sampled_from(["deep", "long int", "overflow", "constant", "bytes", "cut", "random"]))
    if kind == "deep":
        depth = draw(st.integers(65, 50_000))
        opener, closer = draw(st.sampled_from([("[", "]"), ('{"k":', "}")]))
        return (opener * depth + ("1" if opener != "[" else "") + closer * depth).encode()
    if kind == "long int":
        return b"[" + str(draw(st.integers(10**30, 10**60))).encode() * draw(st.integers(1, 100)) + b"]"
    if kind == "overflow":
        return f'{{"x": {draw(st.sampled_from(["", "-"]))}1e{draw(st.integers(309, 100_000))}}}'.encode()
    if kind == "constant":
        return f"[{draw(st.sampled_from(['NaN', 'Infinity', '-Infinity']))}]".encode()
    if kind == "bytes":
        return draw(st.binary(max_size=64))
    document = json.dumps(draw(_json_values(_NASTY_NUMBERS | st.text(max_size=8) | st.integers(-5, 5)))).encode()
    if kind == "cut" and len(document) > 1:
        return document[: draw(st.integers(1, len(document) - 1))]
    return document
