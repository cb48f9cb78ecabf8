"""dask.distributed behind the executor seam (arm_sim.parallel): a LocalCluster on loopback gives the
same NOPS demonstration bags, bit for bit, as the local process pool and serial, and the same batched
NOPS evaluation (reach_cli.evaluation.evaluate_nops) as the demos recorded serially."""

import numpy as np
import pytest

from arm_sim import ArmParams, bags
from nops_planner.demos import generate_demos, planning_times

distributed = pytest.importorskip("distributed")
psutil = pytest.importorskip("psutil")

P = ArmParams()
TARGETS = np.array([[0.22, 0.50], [0.25, 0.48], [0.28, 0.52]])   # short movements: a few s each to plan
LOOPBACK = ("127.0.0.1", "::1")


def no_client_left_open() -> bool:
    """make_executor's executor closes its dask Client on shutdown(): none may be left."""
    try:
        distributed.default_client()
    except ValueError:
        return True
    return False


def close_clients_left_open():
    """Safety net for the fixture's teardown."""
    for _ in range(10):
        try:
            client = distributed.default_client()
        except ValueError:
            return
        client.close()


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(host="127.0.0.1", n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address="127.0.0.1:0", silence_logs=40) as c:
        c.wait_for_workers(2, timeout=120)    # both nannies start their worker, but not in step
        yield c
    close_clients_left_open()


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    summary = generate_demos(P, TARGETS, out, jobs=1, show=False)
    assert summary["planned"] == [1, 2, 3]
    return out


def bag_dirs(path):
    return sorted(d for d in path.iterdir() if d.is_dir())


@pytest.mark.slow
def test_the_cluster_listens_on_loopback_only(cluster):
    assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    workers = cluster.scheduler.workers      # the scheduler's own state (scheduler_info is a lagging copy)
    assert len(workers) == 2
    for address, w in workers.items():
        assert address.startswith("tcp://127.0.0.1:") and w.nanny.startswith("tcp://127.0.0.1:")
    procs = [psutil.Process()] + psutil.Process().children(recursive=True)
    listening = [(p.pid, c.laddr.ip, c.laddr.port) for p in procs for c in p.net_connections(kind="inet")
                 if c.status == psutil.CONN_LISTEN]
    assert len(listening) >= 5          # scheduler, its HTTP server, and per worker a worker and a nanny
    assert all(ip in LOOPBACK for _, ip, _ in listening), listening


@pytest.mark.slow
def test_demos_through_the_scheduler_equal_the_pool_and_serial_bit_for_bit(cluster, serial, tmp_path):
    summaries = {"pool": generate_demos(P, TARGETS, tmp_path / "pool", jobs=2, show=False),
                 "dask": generate_demos(P, TARGETS, tmp_path / "dask", scheduler=cluster.scheduler_address,
                                        show=False)}
    assert no_client_left_open()
    prefix = cluster.scheduler.task_prefixes.get("run_item")
    assert prefix is not None and prefix.all_durations.get("compute", 0.0) > 0.0, \
        "the demos must have been planned by the cluster's workers"
    reference = bag_dirs(serial)
    assert len(reference) == 3
    for name, summary in summaries.items():
        assert summary["planned"] == [1, 2, 3], name
        got = bag_dirs(tmp_path / name)
        assert [d.name for d in got] == [d.name for d in reference], name
        for a, b in zip(reference, got):
            # The bags carry no wall-clock time (offline stamps from the episode id): whole files equal.
            assert (a / f"{a.name}.mcap").read_bytes() == (b / f"{b.name}.mcap").read_bytes(), (name, b)
            assert (a / "metadata.yaml").read_bytes() == (b / "metadata.yaml").read_bytes(), (name, b)
        assert set(planning_times(tmp_path / name)) == {1, 2, 3}
    eps = bags.read_episodes(tmp_path / "dask")
    assert all(e.complete and e.result.reached and e.controller == "nops" for e in eps)


@pytest.mark.slow
def test_batched_nops_evaluation_through_the_scheduler_equals_the_serial_demos(cluster, serial):
    from reach_cli.evaluation import evaluate_nops
    out = evaluate_nops(P, TARGETS, scheduler=cluster.scheduler_address, show=False)
    assert no_client_left_open()
    demos = {tuple(e.target): e for e in bags.read_episodes(serial)}
    assert out["n"] == 3 and len(demos) == 3
    for row in out["episodes"]:
        e = demos[tuple(row["target"])]
        assert row["J"] == e.result.cost and row["reached"] == e.result.reached
        assert row["steps"] == e.result.steps and row["duration"] == e.result.duration
        np.testing.assert_array_equal(np.array(row["commands"]), e.u)
        np.testing.assert_array_equal(np.array(row["hand"]), e.hand)
    assert out["success"] == 1.0
