"""The reasons `handdata audit` flags a hand for, with each reason's threshold, unit and why: the values of the
audit label layer's `{side}_audit_flags` column, which `HandCrops(exclude_flags=...)` and `handdata eval
--exclude-flags` name (the checks themselves: handdata.quality.audit)."""

from __future__ import annotations

from handdata.io.errors import HanddataError

THRESHOLDS = {  # reason -> (threshold, unit, why)
    "bone_length_3d": (0.25, "ratio", "bones keep their length; 25% is beyond fitting noise and foreshortening-free"),
    "reprojection_2d": (8.0, "px", "max(8 px, 8% of the hand's 2D size): annotation noise is a few px"),
    "temporal_jump": (0.01, "m", "1 cm of acceleration in one frame, and 10 MADs above the sequence's own"),
    "frame_offset": (0.6, "ratio", "another offset's error below 60% of the aligned one's: a time shift"),
    "side_swap": (2.0, "ratio", "twice closer to the other hand than to its own, before and after"),
    "outside_image": (0.0, "px", "a valid joint outside the image"),
    "duplicate_joint": (0.01, "of the hand's size", "two joints at one place (at least 1 px)"),
    "collapsed_hand": (8.0, "px", "all valid joints within 8 px"),
    "finger_order": (-0.8, "cosine", "a finger doubling back (consecutive bones opposite)"),
}


def check_reasons(names, option: str = "exclude_flags") -> None:
    """HanddataError naming the first of `names` that is not a reason the audit gives (THRESHOLDS), with a close one."""
    import difflib

    for name in names:
        if name not in THRESHOLDS:
            close = difflib.get_close_matches(str(name), list(THRESHOLDS), n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise HanddataError(None, None, f"{option}: unknown reason {name!r}{hint}; the audit's: "
                                f"{', '.join(THRESHOLDS)}")
