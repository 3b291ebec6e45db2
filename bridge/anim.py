"""Slotted actions on Blender 4.5 LTS and 5.0: one helper for an ID's channel bag (its F-curves).

Both versions store keyframes as action → layer → keyframe strip → channel bag per slot, and both have
`bpy_extras.anim_utils.action_get_channelbag_for_slot`; 5.0 removed the legacy `Action.fcurves` and added
`action_ensure_channelbag_for_slot`, which 4.5 lacks. The creating branch below is that function's body, so the
add-on never reaches for a name one of the two versions does not have.
"""

from __future__ import annotations


def channelbag(idb, ensure: bool = False):
    """The channel bag of `idb`'s assigned action slot, or None (no animation data, action or bag).

    With `ensure`, a missing layer, keyframe strip or bag is created (the action and slot must exist: insert a
    keyframe first)."""
    ad = idb.animation_data
    if ad is None or ad.action is None:
        return None
    if not ensure:
        from bpy_extras import anim_utils

        return anim_utils.action_get_channelbag_for_slot(ad.action, ad.action_slot)
    action = ad.action
    layer = action.layers[0] if len(action.layers) else action.layers.new("Layer")
    strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type="KEYFRAME")
    return strip.channelbag(ad.action_slot, ensure=True)
