"""HDGT in JAX/Flax. ``hdgt_jax.Predictor`` (a trained run as a predictor) and
``hdgt_jax.ScenePrediction`` are imported on first use, so ``import hdgt_jax`` stays cheap."""

__all__ = ["Predictor", "ScenePrediction"]


def __getattr__(name: str):
    if name in __all__:
        from hdgt_jax import predictor

        return getattr(predictor, name)
    raise AttributeError(f"module 'hdgt_jax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
