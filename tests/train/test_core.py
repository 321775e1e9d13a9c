"""train.core's config base: recipe defaults as class keywords, and the expert fields every
expert-labelled config shares (``shards.ExpertConfig``)."""

from __future__ import annotations

import dataclasses

import pytest

from steam_jax.train import core, data, primal2_data, primal2_trainer, shards, trainer
from steam_jax.train.ddg import DDGConfig


def _names(cls):
    return [f.name for f in dataclasses.fields(cls)]


def test_class_keywords_set_inherited_defaults_in_place():
    @dataclasses.dataclass(frozen=True)
    class Toy(core.RunConfig, lr=0.5, dtype="bfloat16"):
        steps: int = 3

    assert _names(Toy) == _names(core.RunConfig) + ["steps"]  # the base's fields keep their places
    toy = Toy()
    assert (toy.lr, toy.dtype, toy.beta1, toy.steps) == (0.5, "bfloat16", 0.9, 3)
    assert Toy.from_dict(toy.to_dict()) == toy
    with pytest.raises(ValueError, match="Toy.dtype"):
        Toy(dtype="float16")  # the base's checks still run
    with pytest.raises(TypeError):
        core.RunConfig()  # the base itself has no lr default


def test_class_keywords_refuse_what_is_not_inherited():
    with pytest.raises(TypeError, match="nope"):
        class Unknown(core.RunConfig, nope=1):
            pass
    with pytest.raises(TypeError, match="lr"):
        class Twice(core.RunConfig, lr=1.0):
            lr: float = 2.0


def test_recipe_defaults():
    assert (trainer.TrainConfig().lr, trainer.TrainConfig().beta2, trainer.TrainConfig().dtype) == (6e-4, 0.95, "bfloat16")
    p2 = primal2_trainer.Primal2TrainConfig()
    assert (p2.lr, p2.grad_clip, p2.beta2, p2.dtype) == (2e-4, 10.0, 0.999, "float32")
    assert _names(trainer.TrainConfig)[:9] == _names(core.RunConfig) == _names(primal2_trainer.Primal2TrainConfig)[:9]
    p2d = primal2_data.Primal2DataConfig()
    assert (p2d.time_limit, p2d.expert_seed, p2d.pad_to) == (20.0, 0, 61)
    for cfg in (data.DataConfig(), DDGConfig()):
        assert (cfg.time_limit, cfg.expert_seed, cfg.pad_to) == (10.0, 0, 21)


@pytest.mark.parametrize("cls", [data.DataConfig, primal2_data.Primal2DataConfig, DDGConfig])
def test_expert_fields_are_written_once(cls):
    assert issubclass(cls, shards.ExpertConfig)
    assert _names(cls)[:3] == ["time_limit", "expert_seed", "pad_to"]
    with pytest.raises(ValueError, match=rf"{cls.__name__}.time_limit must be > 0, got 0"):
        cls(time_limit=0)
    old = {k: v for k, v in reversed(cls().to_dict().items())}  # stored by name: any key order reads back
    assert cls.from_dict(old) == cls()
