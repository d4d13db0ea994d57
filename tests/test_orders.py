"""Trial orders: determinism, counts, block and Latin-square balance, completed-participant
counting. Balance is checked by counting over whole cycles of participants, and the shuffle's
fairness against the uniform distribution (chi-square)."""

from __future__ import annotations

import hashlib
import itertools
import math
import os
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
from scipy import stats

from controller.errors import InputError
from server.orders import (
    OrderPolicy,
    balanced_latin_square,
    make_order,
    participant_seed,
)

C3 = ["C1", "C2", "C3"]
C4 = ["A", "B", "C", "D"]


@pytest.mark.parametrize("policy", list(OrderPolicy))
@pytest.mark.parametrize("conditions", [C3, C4, ["only"]])
@pytest.mark.parametrize("repetitions", [1, 4])
def test_every_condition_runs_repetitions_times(
    policy: OrderPolicy, conditions: list[str], repetitions: int
) -> None:
    order = make_order(
        conditions, repetitions, policy, seed=11, participant_code="P07", completed_participants=3
    )
    assert len(order.conditions_by_slot) == len(conditions) * repetitions
    assert Counter(order.conditions_by_slot) == {c: repetitions for c in conditions}
    assert order.policy is policy
    assert order.provenance()["policy"] == policy.value


@pytest.mark.parametrize("policy", list(OrderPolicy))
def test_same_inputs_give_the_same_order(policy: OrderPolicy) -> None:
    kwargs = {"participant_code": "P03", "completed_participants": 2}
    first = make_order(C4, 3, policy, seed=42, **kwargs)
    again = make_order(list(C4), 3, policy.value, seed=42, **kwargs)
    assert first == again


def test_order_is_the_same_in_a_fresh_interpreter() -> None:
    # A new process has a different str-hash salt: the order must not depend on it.
    code = (
        "from server.orders import make_order;"
        "print(','.join(make_order(['C1','C2','C3'], 4, 'per-participant', 9,"
        " participant_code='P12').conditions_by_slot))"
    )
    outputs = {
        subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            env={**os.environ, "PYTHONHASHSEED": salt},
        ).stdout.strip()
        for salt in ("1", "2")
    }
    here = make_order(C3, 4, "per-participant", 9, participant_code="P12").conditions_by_slot
    assert outputs == {",".join(here)}


def test_pinned_orders_do_not_drift() -> None:
    # Stored studies must be regenerable: the bit stream and an order it gives are pinned.
    assert [int(x) for x in np.random.PCG64(0).random_raw(3)] == [
        11749869230777074271,
        4976686463289251617,
        755828109848996024,
    ]
    assert make_order(C3, 4, "shared", 0).conditions_by_slot == (
        "C1",
        "C1",
        "C1",
        "C2",
        "C3",
        "C2",
        "C2",
        "C1",
        "C3",
        "C2",
        "C3",
        "C3",
    )


def test_participant_seed_is_a_stable_hash_of_seed_and_code() -> None:
    digest = hashlib.sha256(b"phrilab-order:0:P01").digest()
    assert participant_seed(0, "P01") == int.from_bytes(digest[:8], "little") % 2**63
    assert participant_seed(0, "P01") != participant_seed(1, "P01")
    assert participant_seed(0, "P01") != participant_seed(0, "P02")


def test_shared_is_the_same_for_every_participant() -> None:
    orders = {
        make_order(C3, 4, "shared", 5, participant_code=f"P{i:02d}").conditions_by_slot
        for i in range(10)
    }
    assert len(orders) == 1


def test_seed_changes_the_shared_order() -> None:
    orders = {make_order(C3, 4, "shared", seed).conditions_by_slot for seed in range(20)}
    assert len(orders) > 10


def test_per_participant_orders_differ_between_participants() -> None:
    orders = [
        make_order(C3, 4, "per-participant", 5, participant_code=f"P{i:02d}") for i in range(20)
    ]
    assert len({o.conditions_by_slot for o in orders}) > 15
    assert len({o.rng_seed for o in orders}) == 20
    assert all(o.seed == 5 for o in orders)


def test_blocked_order_holds_each_condition_once_per_block() -> None:
    for i in range(30):
        order = make_order(C4, 5, "blocked", 3, participant_code=f"P{i}").conditions_by_slot
        blocks = [order[k : k + len(C4)] for k in range(0, len(order), len(C4))]
        assert len(blocks) == 5
        assert all(sorted(block) == sorted(C4) for block in blocks)


def test_blocks_are_shuffled_independently() -> None:
    order = make_order(C4, 6, "blocked", 1, participant_code="P01").conditions_by_slot
    blocks = {order[k : k + 4] for k in range(0, 24, 4)}
    assert len(blocks) > 1


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6, 7, 8])
def test_williams_square_balances_positions_and_carry_over(n: int) -> None:
    rows = balanced_latin_square(n)
    assert len(rows) == (2 * n if n % 2 and n > 1 else n)
    per_position = len(rows) // n
    for position in range(n):
        assert Counter(row[position] for row in rows) == {s: per_position for s in range(n)}
    pairs = Counter((row[i], row[i + 1]) for row in rows for i in range(n - 1))
    expected = {(a, b): per_position for a, b in itertools.permutations(range(n), 2)}
    assert pairs == expected
    assert all(sorted(row) == list(range(n)) for row in rows)


@pytest.mark.parametrize("conditions", [C3, C4, ["a", "b", "c", "d", "e", "f"]])
def test_latin_square_balances_a_full_cycle_of_completed_participants(
    conditions: list[str],
) -> None:
    n = len(conditions)
    cycle = 2 * n if n % 2 else n
    orders = [
        make_order(conditions, 2, "latin-square", 17, completed_participants=k)
        for k in range(cycle)
    ]
    assert {o.latin_square_rows for o in orders} == {cycle}
    assert [o.latin_square_row for o in orders] == list(range(cycle))
    firsts = [o.conditions_by_slot[:n] for o in orders]
    for position in range(n):
        assert Counter(f[position] for f in firsts) == {c: cycle // n for c in conditions}
    carry = Counter((f[i], f[i + 1]) for f in firsts for i in range(n - 1))
    assert set(carry.values()) == {cycle // n}
    assert len(carry) == n * (n - 1)
    # R repetitions repeat the participant's row.
    assert all(o.conditions_by_slot == o.conditions_by_slot[:n] * 2 for o in orders)


def test_latin_square_row_cycles_with_completed_participants() -> None:
    a = make_order(C4, 1, "latin-square", 2, completed_participants=1)
    b = make_order(C4, 1, "latin-square", 2, completed_participants=5)
    c = make_order(C4, 1, "latin-square", 2, completed_participants=2)
    assert a.conditions_by_slot == b.conditions_by_slot
    assert a.conditions_by_slot != c.conditions_by_slot
    assert a.provenance()["completed_participants"] == 1


def test_shuffle_is_uniform_over_permutations() -> None:
    # 6 permutations of 3 conditions: each equally likely, chi-square against uniform.
    n_orders = 6000
    counts = Counter(
        make_order(C3, 1, "shared", seed).conditions_by_slot for seed in range(n_orders)
    )
    assert len(counts) == math.factorial(3)
    result = stats.chisquare(list(counts.values()))
    assert result.pvalue > 1e-3


def test_provenance_is_json_ready_and_complete() -> None:
    import json

    order = make_order(C3, 4, "latin-square", 8, participant_code="P2", completed_participants=7)
    doc = json.loads(json.dumps(order.provenance()))
    assert doc == {
        "policy": "latin-square",
        "seed": 8,
        "rng_seed": 8,
        "conditions": C3,
        "repetitions": 4,
        "participant_code": "P2",
        "completed_participants": 7,
        "latin_square_row": 7 % 6,
        "latin_square_rows": 6,
    }


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"conditions": []}, "at least one condition"),
        ({"conditions": ["C1", "C1"]}, "duplicate"),
        ({"conditions": "C1"}, "list of names"),
        ({"conditions": ["C1", ""]}, "non-empty"),
        ({"repetitions": 0}, "repetitions"),
        ({"seed": -1}, "seed"),
        ({"seed": 2**63}, "seed"),
        ({"policy": "random"}, "unknown order policy"),
        ({"policy": "per-participant"}, "participant code"),
        ({"policy": "blocked"}, "participant code"),
        ({"policy": "latin-square"}, "completed participants"),
    ],
)
def test_bad_inputs_are_refused(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {"conditions": C3, "repetitions": 2, "policy": "shared", "seed": 1}
    args.update(kwargs)
    with pytest.raises(InputError, match=message):
        make_order(**args)  # type: ignore[arg-type]
