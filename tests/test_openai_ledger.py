"""The token and cost ledger of remote language-model calls."""

from __future__ import annotations

import json

import pytest

from gptdriver.errors import GptDriverError
from gptdriver.planners.lm.ledger import Ledger, LedgerEntry, LedgerSummary, Prices, read_ledger


def entry(prompt_tokens=100, completion_tokens=20, error=None, key="k", text="answer", model="m") -> LedgerEntry:
    cost = Prices(1.0, 4.0).cost(prompt_tokens, completion_tokens)
    return LedgerEntry(model, prompt_tokens, completion_tokens, cost, 0.5, 1, error=error, prompt_key=key, text=text)


def test_prices_are_per_million_tokens():
    assert Prices(0.15, 0.60).cost(1_000_000, 500_000) == pytest.approx(0.45)
    assert Prices().cost(10_000, 10_000) == 0.0
    with pytest.raises(GptDriverError, match="non-negative"):
        Prices(-0.1, 1.0)


def test_entries_survive_a_new_process_and_sum_up(tmp_path):
    path = tmp_path / "runs" / "ledger.jsonl"
    first = Ledger(path)
    first.record(entry(key="a"))
    first.record(entry(key="b", prompt_tokens=50, model="n"))
    second = Ledger(path)
    second.record(entry(key="c", error="HTTP 500 (gave up after 6 attempts)", prompt_tokens=0, completion_tokens=0))
    assert second.session_summary().requests == 1
    total = second.file_summary()
    assert (total.requests, total.failed, total.prompt_tokens, total.completion_tokens) == (3, 1, 150, 40)
    assert total.cost_usd == pytest.approx(Prices(1.0, 4.0).cost(150, 40))
    assert total.models == ("m", "n")
    assert "3 requests (1 failed" in total.line() and "$" in total.line()
    assert second.answer("a").text == "answer" and second.answer("b") is not None
    assert second.answer("c") is None  # the failed request is not an answer


def test_a_torn_line_from_a_killed_run_is_skipped(tmp_path):
    path = tmp_path / "ledger.jsonl"
    Ledger(path).record(entry(key="a"))
    with path.open("a") as handle:
        handle.write('{"model": "m", "prompt_tok')  # the write a kill cut short
    resumed = Ledger(path)
    resumed.record(entry(key="b"))
    assert [e.prompt_key for e in read_ledger(path)] == ["a", "b"]


def test_a_line_that_is_not_an_entry_is_an_error_naming_it(tmp_path):
    path = tmp_path / "ledger.jsonl"
    Ledger(path).record(entry())
    with path.open("a") as handle:
        handle.write(json.dumps({"model": "m", "tokens": 3}) + "\n")
    with pytest.raises(GptDriverError, match=r"ledger.jsonl:2: not a ledger entry"):
        read_ledger(path)


def test_an_empty_summary_reads_well():
    assert LedgerSummary.of([]).line().startswith("0 requests")
    assert read_ledger("/nonexistent/ledger.jsonl") == []
