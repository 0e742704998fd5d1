"""The adversarial attack (PGD on a transmitted feature) and `stamp bench adversarial`'s harness, on real models and scenes."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stamp_deploy.baselines.end_to_end import build_end_to_end
from stamp_deploy.baselines.shared import AlignedEncoder
from stamp_deploy.cfa.translator import AdapterReverterPair
from stamp_deploy.evaluate.adversarial import (
    FRAMEWORKS,
    PAPER,
    AttackRecipe,
    adversarial_bench,
    adversarial_figure,
    adversarial_markdown,
    attack_roles,
    attackable,
    channel_scale,
    pgd_perturb,
    train_heal_victim,
)
from stamp_deploy.evaluate.comparison import Comparison, ComparisonRecipe, ProtocolAsAgent
from stamp_deploy.models.agent import FeatureBatch, select_agents
from stamp_deploy.world.dataset import first_scenes
from stamp_deploy.world.loader import collate_scenes
from stamp_deploy.zoo.resolve import resolve_agent

STAMP = str(Path(sys.executable).with_name("stamp"))
A1, A2 = "protocol", "agent1-lidar-voxel-attn-det"


@pytest.fixture(scope="module")
def scenes(tiny_zoo):
    return {split: first_scenes(split, 2, tiny_zoo["root"], 0) for split in ("train", "test")}


@pytest.fixture(scope="module")
def attack_case(scenes):
    """The zoo protocol (real weights) on a real test scene: CAV 1's feature, and the detection loss of fusing it with the ego's."""
    model = resolve_agent(A1).eval()
    scene = next(s for s in scenes["test"] if s.num_agents >= 2)
    two = select_agents(collate_scenes([scene]), [0, 1])
    with torch.no_grad():
        feats = model.encode(two)
    sub = FeatureBatch([scene], torch.tensor([2]), two.lidar_pose)
    targets = model.head.targets([scene], [0], [[1]])

    def objective(m):
        return model.head.loss(model.decode(model.fuse(torch.cat([feats[0:1], m]), sub)), targets)[0]

    return model, feats[1:2], objective


def test_pgd_stays_in_the_bound_raises_the_objective_and_is_deterministic(attack_case):
    model, message, objective = attack_case
    flags = [p.requires_grad for p in model.parameters()]
    before = message.clone()
    scale = channel_scale(message)
    assert scale.shape == (1, message.shape[1], 1, 1) and (scale > 0).any()

    def run(seed, **kw):
        return pgd_perturb(message, objective, 0.2, 4, 0.1, scale, generator=torch.Generator().manual_seed(seed), **kw)  # noqa: E731

    adv = run(0, random_start=True)
    delta = (adv - message).abs()
    assert bool((delta <= 0.2 * scale + 1e-6).all())
    assert torch.isclose(delta.amax(dim=(2, 3)), 0.2 * scale[:, :, 0, 0]).any()  # sign steps reach the bound
    with torch.no_grad():
        clean, attacked = float(objective(message)), float(objective(adv))
        noise = torch.sign(torch.randn(message.shape, generator=torch.Generator().manual_seed(5))) * 0.2 * scale
        random_noise = float(objective(message + noise))
    assert attacked > clean and attacked > random_noise  # the ascent beats noise of the same size
    assert torch.equal(adv, run(0, random_start=True))  # seeded: the same perturbation
    assert not torch.equal(adv, run(1, random_start=True))
    assert torch.equal(run(0), run(1))  # no random start: deterministic whatever the generator
    assert torch.equal(message, before) and not adv.requires_grad
    assert all(p.grad is None for p in model.parameters())  # no gradient leaks into the model
    assert [p.requires_grad for p in model.parameters()] == flags
    absolute = pgd_perturb(message, objective, 0.01, 1, 0.01)  # scale None: an absolute bound
    assert float((absolute - message).abs().max()) == pytest.approx(0.01, rel=1e-4)
    with torch.no_grad():
        assert torch.equal(pgd_perturb(message, objective, 0.0, 2, 0.0, scale), message)


def test_pgd_refuses_bad_input(attack_case):
    _, message, objective = attack_case
    with pytest.raises(ValueError, match="scalar"):
        pgd_perturb(message, lambda m: m.sum(dim=1), 0.1, 1, 0.1)
    with pytest.raises(ValueError, match="does not depend on the message"):
        pgd_perturb(message, lambda m: torch.ones((), requires_grad=True) * 2, 0.1, 1, 0.1)
    with pytest.raises(ValueError, match=">= 0"):
        pgd_perturb(message, objective, -0.1, 1, 0.1)
    with pytest.raises(ValueError, match="does not broadcast"):
        pgd_perturb(message, objective, 0.1, 1, 0.1, torch.ones(3))
    with pytest.raises(ValueError, match="--steps"):
        AttackRecipe(steps=0)
    assert AttackRecipe(epsilon=0.3, steps=10).step == pytest.approx(0.075)  # Madry et al.'s 2.5 epsilon / steps


@pytest.fixture(scope="module")
def comparison():
    """The comparison's structure on real models: the zoo's agents, fresh (untrained) pairs, HEAL encoders and joint model."""
    names = [A1, A2]
    agents = {n: resolve_agent(n) for n in names}
    base = agents[A1]
    pairs = {
        A1: ProtocolAsAgent(),
        A2: AdapterReverterPair(agents[A2].feature_spec, base.feature_spec, hidden=8, blocks=1),
    }
    torch.manual_seed(0)
    return Comparison(
        names,
        agents,
        A1,
        pairs,
        {A2: AlignedEncoder.of(agents[A2], base.feature_spec)},
        build_end_to_end(names, agents),
        {},
        ComparisonRecipe(train_samples=2, val_samples=1, epochs=1),
    )


def test_bench_scores_every_framework_before_and_after(comparison, scenes, tiny_zoo, tmp_path):
    assert attack_roles(comparison) == (A2, A1)
    with pytest.raises(ValueError, match="protocol model itself"):
        attack_roles(comparison, victim=A1, attacker=A2)
    with pytest.raises(ValueError, match="different agents"):
        attack_roles(comparison, victim=A2, attacker=A2)
    assert attackable(scenes["test"], 1e6) == [i for i, s in enumerate(scenes["test"]) if s.num_agents >= 2]
    assert attackable(scenes["test"], 0.0) == []

    base = comparison.base
    start = {
        **{f"fusion.{k}": v.clone() for k, v in base.fusion.state_dict().items()},
        **{f"head.{k}": v.clone() for k, v in base.head.state_dict().items()},
    }
    own, cost = train_heal_victim(comparison, A2, tmp_path / "baselines", root=tiny_zoo["root"])
    changed = [k for k, v in own.state_dict().items() if v.is_floating_point() and not torch.equal(v, start[k])]
    assert changed and cost["parameters"] == sum(
        p.numel() for p in own.parameters()
    )  # fine-tuned from a copy of the base's
    assert all(
        torch.equal(v, start[f"fusion.{k}"]) for k, v in base.fusion.state_dict().items()
    )  # the base's left as it was
    again, cost2 = train_heal_victim(
        comparison, A2, tmp_path / "baselines", root=tiny_zoo["root"]
    )  # reused, not retrained
    assert cost2 == cost and all(
        torch.equal(a, b) for a, b in zip(again.state_dict().values(), own.state_dict().values())
    )

    seen = []
    attacks = [AttackRecipe(epsilon=0.5, steps=2), AttackRecipe(epsilon=2.0, steps=2)]
    r = adversarial_bench(comparison, scenes["test"], own, attacks, progress=seen.append)
    assert len(seen) == len(scenes["test"]) and r["scenes"] == len(attackable(scenes["test"], 70.0)) >= 1
    assert (
        (r["victim"], r["attacker"]) == (A2, A1)
        and r["paper"] == PAPER
        and list(r["attacks"]) == ["epsilon=0.5", "epsilon=2"]
    )
    assert list(r["results"]) == list(FRAMEWORKS)
    for row, v in r["results"].items():
        assert 0.0 <= v["before"]["ap@0.5"] <= 1.0 and v["before"]["num_gt"] > 0
        for label, after in v["after"].items():
            assert 0.0 <= after["ap@0.5"] <= 1.0 and after["num_gt"] == v["before"]["num_gt"]
            assert v["drop_ap@0.5"][label] == pytest.approx(v["before"]["ap@0.5"] - after["ap@0.5"])
            # the attack raises what it optimises
            assert v["mean_loss"][label]["surrogate"] > v["mean_loss"]["clean"]["surrogate"], (row, label)
    heal, shared = r["results"]["HEAL-style"]["mean_loss"], r["results"]["HEAL-style, shared base"]["mean_loss"]
    assert heal["epsilon=2"]["surrogate"] == shared["epsilon=2"]["surrogate"]  # one attack, two victims
    # the shared base is the surrogate itself (white box): the victim's loss rises too
    assert shared["epsilon=2"]["victim"] > shared["clean"]["victim"]
    assert 0.5 - 1e-5 <= r["max_perturbation_over_std"]["epsilon=0.5"] <= 0.5 + 1e-5
    assert set(r["checks"]["stamp_drop_smaller_than_end_to_end"]) == {"epsilon=0.5", "epsilon=2"}
    text = adversarial_markdown(r)
    assert (
        "| paper (V2V4Real), after attack | 0.087 | 0.506 | 0.503 | – |" in text and "| after attack, ε = 2 |" in text
    )
    short = adversarial_markdown(r, notes=False)
    assert short.splitlines()[:7] == text.splitlines()[:7] and "White box" not in short and "STAMP's drop" in short
    with pytest.raises(ValueError, match="distinct bounds"):
        adversarial_bench(
            comparison, scenes["test"], own, [AttackRecipe(epsilon=0.5), AttackRecipe(epsilon=0.5, steps=3)]
        )
    from stamp_deploy.world.preview import save_figure

    png = save_figure(adversarial_figure(r), tmp_path / "adv.png")
    assert Path(png).read_bytes()[:4] == b"\x89PNG"
    assert np.isfinite([v["mean_loss"]["epsilon=2"]["victim"] for v in r["results"].values()]).all()


def test_cli_refuses_bad_input():
    r = subprocess.run([STAMP, "bench", "adversarial", "--victim", "nobody"], capture_output=True, text=True)
    assert (
        r.returncode == 2 and "--victim 'nobody' is not one of the agents" in r.stderr and "Traceback" not in r.stderr
    )
