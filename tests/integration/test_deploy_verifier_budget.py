"""A verifier child that overruns its budget is killed and replaced: no artifact holds the rig's checks for longer."""

from __future__ import annotations

import time

import pytest

from core.errors import DeployRejected
from runtime.deploy import verifier as verifier_mod
from runtime.deploy.admission import Policy
from runtime.deploy.artifact import build_artifact, encode
from runtime.deploy.pki import make_signing_key
from runtime.deploy.signing import load_private_key, sign_artifact
from runtime.deploy.standin import example_fis
from runtime.deploy.validation import RigFacts

pytestmark = pytest.mark.timeout(240)


def _big(n_rules: int) -> dict:
    fis = example_fis(level_V=0.5, name="big")
    for i, v in enumerate(fis["inputs"]):
        v["mfs"] = [{"name": f"r{r + 1}", "type": "gaussmf", "params": [0.3, -1 + 2 * ((r * 7 + i) % 97) / 97]}
                    for r in range(n_rules)]
    fis["outputs"][0]["mfs"] = [{"name": f"r{r + 1}", "type": "gaussmf", "params": [0.1, 0.5]}
                                for r in range(n_rules)]
    fis["rules"] = [{"if": [r + 1] * 3, "then": [r + 1], "weight": 1.0} for r in range(n_rules)]
    return fis


def test_an_overrunning_check_is_killed_and_the_next_artifact_is_checked_by_a_new_child(tmp_path, monkeypatch):
    monkeypatch.setattr(verifier_mod, "BUDGET_MARGIN_S", 0.0)  # no cooperative slack: the hard limit acts
    priv, pub = make_signing_key(tmp_path, "k")
    key = load_private_key(priv)
    facts = RigFacts("testrig")
    proc = verifier_mod.VerifierProcess(facts, [pub])
    try:
        first_pid = proc._proc.pid
        slow = sign_artifact(build_artifact(_big(2800), {"rig": "testrig"}, sequence=1), key)
        t0 = time.monotonic()
        with pytest.raises(DeployRejected, match="did not finish within"):
            proc.admit(encode(slow), False, policy=Policy(budget_s=0.3))
        assert time.monotonic() - t0 < 3.0  # 0.3 s budget, then the kill (parsing 2,800 rules alone takes longer)
        assert proc._proc.returncode == -9  # killed, not left running in the background
        good = sign_artifact(build_artifact(example_fis(level_V=0.7), {"rig": "testrig"}, sequence=2), key)
        found = proc.admit(encode(good), False, policy=Policy(budget_s=60.0))
        assert found.meta["sequence"] == 2 and proc._proc.pid != first_pid
    finally:
        proc.close()
