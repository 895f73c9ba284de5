"""Assets: object models, background textures and environment maps."""

from synth.assets.registry import BUNDLED, Asset, AssetLibrary

__all__ = ["Asset", "AssetLibrary", "BUNDLED"]
