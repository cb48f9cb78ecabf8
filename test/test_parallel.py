"""The executor seam: results in item order, and a serial run keeps what finished before a failure."""

import pytest

from arm_sim import parallel


def _square_or_fail(x):
    if x == 3:
        raise RuntimeError("item 3 fails")
    return x * x


def test_serial_run_hands_on_each_result_before_the_next_item_starts():
    seen = []
    with pytest.raises(RuntimeError, match="item 3 fails"):
        parallel.run_items(_square_or_fail, range(6), parallel.SerialExecutor(), "squares",
                           on_result=lambda i, r: seen.append((i, r)), show=False)
    assert seen == [(0, 0), (1, 1), (2, 4)]


def test_results_come_back_in_item_order_from_serial_and_process_pool():
    items = [5, 1, 4, 2]
    serial = parallel.run_items(abs, items, parallel.SerialExecutor(), "abs", show=False)
    ex = parallel.make_executor(2)
    try:
        pooled = parallel.run_items(abs, items, ex, "abs", show=False)
    finally:
        ex.shutdown(wait=True)
    assert serial == pooled == items
