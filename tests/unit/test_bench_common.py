"""The benchmarks' shared helpers."""

import asyncio
from concurrent.futures import ThreadPoolExecutor

import pytest

from server.bench.common import run_coroutine


async def _answer(value):
    await asyncio.sleep(0)
    return value


async def _fail():
    raise ValueError("the step timed out")


def _run_in_a_loop_of_its_own(coroutine):
    # a thread of its own: in a suite that ran a browser test first, this thread already runs
    # Playwright's loop, and neither asyncio.run nor run_until_complete may start another here
    with ThreadPoolExecutor(1) as caller:
        return caller.submit(asyncio.run, coroutine).result()


def test_run_coroutine_returns_the_result_without_a_running_loop():
    assert run_coroutine(_answer(42)) == 42


def test_run_coroutine_runs_beside_a_loop_that_already_runs_in_this_thread():
    # what Playwright's sync API does to the main thread of a test session
    async def caller():
        return run_coroutine(_answer("inner"))

    assert _run_in_a_loop_of_its_own(caller()) == "inner"


def test_run_coroutine_raises_the_coroutine_s_error_in_the_caller():
    async def caller():
        with pytest.raises(ValueError, match="timed out"):
            run_coroutine(_fail())

    _run_in_a_loop_of_its_own(caller())
