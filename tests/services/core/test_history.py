"""The handler's memory: waiting shots, remembered trains, pruning to the window."""

from services.core.history import PAST_TRAINS_NS, History
from twin.events import Dispense, Passage

NS = 1_000_000_000


def shot(event_id: str, lubricator: str, time_s: int, train: str | None) -> Dispense:
    return Dispense(event_id, lubricator, time_s * NS, mass_g=1.0, target="rail", train_id=train)


def passage(train: str, exit_s: int) -> Passage:
    return Passage(f"p/{train}", "T1", "metro_3car", train, (exit_s - 60) * NS, exit_s * NS)


def test_a_train_takes_its_own_waiting_shots_and_leaves_the_others_waiting() -> None:
    memory = History.empty(["T1", "T2"])
    a, b, c = shot("a", "L1", 1, "x"), shot("b", "L2", 2, "x"), shot("c", "L1", 3, "y")
    for d in (a, b, c):
        memory.wait_for_train(d)
    assert memory.take_waiting("x", lambda d: d.lubricator == "L1") == [a]
    assert memory.pending == {"y": [c], "x": [b]}
    assert memory.take_waiting("nobody", lambda d: True) == []


def test_expired_shots_leave_in_arrival_order_and_the_rest_keep_their_place() -> None:
    memory = History.empty(["T1"])
    shots = [shot("a", "L1", 10, "x"), shot("b", "L1", 50, "x"), shot("c", "L1", 20, "y")]
    for d in shots:
        memory.wait_for_train(d)
    assert memory.take_expired(20 * NS) == [shots[0], shots[2]]  # at the deadline counts
    assert memory.pending == {"x": [shots[1]]}


def test_items_are_numbered_in_arrival_order() -> None:
    memory = History.empty(["T1"])
    first, second = memory.new_item(9, None, []), memory.new_item(3, None, [])
    assert (first.order, second.order) == (1, 2) and second.key == (3, 2)


def test_pruning_keeps_the_newest_item_and_remembers_trains_for_a_day() -> None:
    memory = History.empty(["T1"])
    for train, exit_s in (("a", 100), ("b", 200), ("c", 300)):
        item = memory.new_item(exit_s * NS, passage(train, exit_s), [])
        memory.tracks["T1"].append(item)
        memory.mark_applied("T1", item)
    memory.prune(window_start_ns=1000 * NS, forget_before_ns=0)
    assert [i.passage.train_id for i in memory.tracks["T1"] if i.passage] == ["c"]
    assert set(memory.applied_trains) == {"c"}
    assert memory.past_trains == {"a": 100 * NS, "b": 200 * NS}
    assert memory.has_run("a") and memory.has_run("c") and not memory.has_run("d")
    memory.prune(window_start_ns=1000 * NS, forget_before_ns=150 * NS)
    assert memory.past_trains == {"b": 200 * NS}
    assert PAST_TRAINS_NS == 86_400 * NS


def test_a_train_remembered_again_is_not_forgotten_by_its_older_entry() -> None:
    memory = History.empty(["T1"])
    memory.remember_train("a", 100 * NS)
    memory.remember_train("a", 500 * NS)  # the same train id ran again
    memory.prune(window_start_ns=0, forget_before_ns=200 * NS)
    assert memory.past_trains == {"a": 500 * NS}


def naive_waiting(memory: History, lubricator: str) -> int:
    return sum(d.lubricator == lubricator for ds in memory.pending.values() for d in ds)


def test_the_waiting_bound_counts_per_lubricator_as_a_scan_of_every_waiting_shot() -> None:
    from services.core.history import MAX_WAITING_PER_LUBRICATOR as most

    memory = History.empty(["T1"])
    for k in range(most):
        assert memory.wait_for_train(shot(f"a{k}", "L1", k, f"t{k % 3}"))
    assert memory.wait_for_train(shot("b", "L2", 1, "t0"))  # another unit has its own bound
    assert not memory.wait_for_train(shot("over", "L1", 99, "t9"))  # L1 holds the most
    assert naive_waiting(memory, "L1") == most and "over" not in str(memory.pending)
    taken = memory.take_waiting("t0", lambda d: d.lubricator == "L1")
    assert len(taken) == (most + 2) // 3 and naive_waiting(memory, "L1") == most - len(taken)
    assert memory.wait_for_train(shot("again", "L1", 100, "t9"))  # room again, as counted
    expired = memory.take_expired(10 * NS)
    assert expired and naive_waiting(memory, "L1") == most - len(taken) + 1 - sum(
        d.lubricator == "L1" for d in expired)
    while naive_waiting(memory, "L1") < most:
        assert memory.wait_for_train(shot(f"c{naive_waiting(memory, 'L1')}", "L1", 200, "t5"))
    assert not memory.wait_for_train(shot("over2", "L1", 300, "t9"))


def test_a_restored_history_counts_its_waiting_shots_when_first_asked() -> None:
    from services.core.history import MAX_WAITING_PER_LUBRICATOR as most

    shots = [shot(f"a{k}", "L1", k, "x") for k in range(most)]
    memory = History({"T1": []}, pending={"x": list(shots)})  # as the state codec builds it
    assert not memory.wait_for_train(shot("over", "L1", 99, "y"))
    assert memory.take_waiting("x", lambda d: True) == shots
    assert memory.wait_for_train(shot("now", "L1", 100, "y"))


def test_a_shot_left_waiting_expires_at_its_own_time_after_an_earlier_expiry() -> None:
    memory = History.empty(["T1"])
    a, b, c = shot("a", "L1", 10, "x"), shot("b", "L1", 40, "x"), shot("c", "L2", 60, "y")
    for d in (a, b, c):
        memory.wait_for_train(d)
    assert memory.take_expired(20 * NS) == [a]
    assert memory.take_expired(39 * NS) == []  # the next one due is b, at 40 s
    assert memory.take_expired(40 * NS) == [b]
    assert memory.take_expired(60 * NS) == [c] and memory.pending == {}
