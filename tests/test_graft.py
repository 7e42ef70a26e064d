"""Grafting one tool's policy from other models (``models.graft``) on tiny synthetic runs: that
policy becomes the donor's in every member, everything else stays the base's, plans stay reusable,
and donors that would see other inputs are refused."""

import json
import shutil

import pytest
import torch

from diffskill_ros.data import make_synthetic_dataset
from diffskill_ros.models import load_skill_models
from diffskill_ros.models.checkpoint import planning_weights_digest
from diffskill_ros.models.graft import graft_policy, main
from diffskill_ros.models.policy import policy_members
from diffskill_ros.train import TrainConfig
from diffskill_ros.train.run import train_run

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A 2-member base run and a single-policy donor (another seed) on the same demos."""
    root = tmp_path_factory.mktemp("graft")
    make_synthetic_dataset(root / "data", n_traj=10, T=4, seed=0)
    common = dict(vae_epochs=1, skill_epochs=1, bc_epochs=1, batch_size=16, vae_batch_size=16, n_buffer_neg=16,
                  n_random_neg=16, head_hidden=(32, 32), tensorboard=False, progress=False)
    train_run(root / "data", root / "base", TrainConfig(**common, policy_ensemble=2))
    train_run(root / "data", root / "donor", TrainConfig(**common, policy_ensemble=1, seed=1))
    return root


def test_the_grafted_policy_is_the_donors_and_the_rest_the_bases(runs, tmp_path):
    base, donor, out = runs / "base", runs / "donor", tmp_path / "grafted"
    record = graft_policy(base, "rolling_pin", donor, out)
    b, d, g = (load_skill_models(p, parts=("vae", "skills", "bc")) for p in (base, donor, out))
    k = g.tool_id("rolling_pin")
    obs, goal = torch.rand(3, 4, 64, 64), torch.rand(3, 4, 64, 64)
    with torch.no_grad():
        want = d.policies[k](obs, goal)
        for member in policy_members(g.policies[k]):  # every member is the donor's single policy
            got = member(obs, goal)
            assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
        assert torch.allclose(g.policies[k](obs, goal)[0], want[0], atol=1e-6)
        other = 1 - k
        assert torch.equal(g.policies[other](obs, goal)[0], b.policies[other](obs, goal)[0])
    base_state, grafted = b.state_dict(), g.state_dict()
    assert all(torch.equal(base_state[n], t) for n, t in grafted.items() if not n.startswith(f"policies.{k}."))
    assert any(not torch.equal(base_state[n], t) for n, t in grafted.items() if n.startswith(f"policies.{k}."))
    assert planning_weights_digest(out) == planning_weights_digest(base)  # the heads: the same plans
    saved = json.loads((out / "checkpoint.json").read_text())["extra"]["grafts"]
    assert saved == [record] and (record["tool"], record["donor_members"], record["members"]) == ("rolling_pin", 1, 2)


def test_members_mix_the_base_and_the_donor(runs, tmp_path):
    """--members 1: member 0 stays the base's, member 1 becomes the donor's; the ensemble's action
    is their mean."""
    base, donor, out = runs / "base", runs / "donor", tmp_path / "mixed"
    record = graft_policy(base, "rolling_pin", donor, out, members=[1])
    assert record["replaced_members"] == [1]
    b, d, g = (load_skill_models(p, parts=("vae", "skills")) for p in (base, donor, out))
    k = g.tool_id("rolling_pin")
    obs, goal = torch.rand(3, 4, 64, 64), torch.rand(3, 4, 64, 64)
    with torch.no_grad():
        kept, taken = policy_members(g.policies[k])
        assert torch.equal(kept(obs, goal)[0], policy_members(b.policies[k])[0](obs, goal)[0])
        assert torch.equal(taken(obs, goal)[0], d.policies[k](obs, goal)[0])
        mean = (policy_members(b.policies[k])[0](obs, goal)[0] + d.policies[k](obs, goal)[0]) / 2
        assert torch.allclose(g.policies[k](obs, goal)[0], mean, atol=1e-6)
        assert not torch.allclose(g.policies[k](obs, goal)[0], b.policies[k](obs, goal)[0], atol=1e-6)
    for bad in ([], [2], [1, 1], [-1]):
        with pytest.raises(ValueError, match="distinct indices"):
            graft_policy(base, "rolling_pin", donor, tmp_path / f"bad{len(bad)}{bad[:1]}", members=bad)
    assert main(["--base", str(base), "--tool", "rolling_pin", "--donor", str(donor), "--out", str(tmp_path / "cli"),
                 "--members", "0"]) == 0
    assert json.loads((tmp_path / "cli" / "checkpoint.json").read_text())["extra"]["grafts"][-1]["replaced_members"] == [0]


def test_donors_that_do_not_fit_are_refused(runs, tmp_path, capsys):
    base, donor = runs / "base", runs / "donor"
    with pytest.raises(ValueError, match="is --base"):
        graft_policy(base, "rolling_pin", donor, base)
    with pytest.raises(ValueError, match="unknown tool"):
        graft_policy(base, "knife", donor, tmp_path / "a")
    # a 2-member donor into a single policy: which member?
    with pytest.raises(ValueError, match="policy members"):
        graft_policy(donor, "rolling_pin", base, tmp_path / "b")
    # another depth range: the donor was trained on other inputs
    other = tmp_path / "other"
    shutil.copytree(donor, other)
    ckpt = json.loads((other / "checkpoint.json").read_text())
    ckpt["normalization"]["depth_far"] += 0.1
    (other / "checkpoint.json").write_text(json.dumps(ckpt))
    with pytest.raises(ValueError, match="normalisation"):
        graft_policy(base, "rolling_pin", other, tmp_path / "c")
    assert main(["--base", str(base), "--tool", "rolling_pin", "--donor", str(tmp_path / "none"),
                 "--out", str(tmp_path / "d")]) == 2
    assert "error" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "donor" in capsys.readouterr().out
