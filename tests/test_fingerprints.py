"""Behaviour pinned bit for bit: every closed loop of tests/fingerprint_cases.py reproduces the fingerprint it had
when the table below was taken (on the code before the filters' redesign, issue 27). A refactor that moves any bit of
any observation, reward or applied action fails here, whatever the other tests say.

If a dependency's new release changes the last bits (numpy, piqp, numba), the fingerprints are retaken by
``python tests/fingerprint_cases.py`` only after the closed loops are shown to agree to rounding with the old
release's, and the commit says so.
"""

from __future__ import annotations

import pytest

from fingerprint_cases import CASES, run

FINGERPRINTS = {
    "cart certified max push": "f5b76dfa0c80e592",
    "cart certified square wave": "3ed44b062170c9ec",
    "cart bare square wave": "32ea354c5547e5cf",
    "cart certified held random": "826043e05bef1a98",
    "cart between samples": "3ed44b062170c9ec",
    "cart blended square wave": "16a256b6908d0692",
    "arm certified max": "6e289082fd6eeccf",
    "arm bare max": "6ea27c6e93ec2d2d",
    "arm certified held random": "b1a65d9b7e8ca1e8",
    "arm blended held random": "5a8a695323eaa1f0",
    "arm output metric": "fa1c572860ffbda8",
    "cart vector sync": "897cdbe725bf39cd",
    "arm vector sync": "08e0dfca0f764c7f",
    "arm vector sync bare": "9ae31313a7cc8073",
    "arm vector sb3 dummy": "02c7f1f7ffa42ad6",
    "arm vector async": "35f4b518036f4f3f",
    "cart vector sb3 subproc": "8a7f95f8789b24df",
    "cart ecbf-clf-qp": "64de2b0a33f2e8be",
    "arm ecbf-clf-qp": "1768020e5020f076",
    "arm ecbf-clf-qp bare": "1768020e5020f076",
    "arm ecbf-clf-qp limit-aware": "f88df29404fa2271",  # taken when the limit-aware reference came (issue 29)
}


def test_every_case_is_pinned():
    assert set(FINGERPRINTS) == set(CASES)


@pytest.mark.parametrize("name", [pytest.param(name, marks=[pytest.mark.slow] if CASES[name][0] else [])
                                  for name in CASES])
def test_the_closed_loop_is_bit_for_bit_what_it_was(name):
    assert run(name) == FINGERPRINTS[name]
