"""Shipped artefacts (body space, weights, joint regressor); see MODEL_CARD.md."""
