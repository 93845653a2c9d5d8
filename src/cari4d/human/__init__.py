"""The human track: the whole-sequence body fit to 2D landmarks (`fit`) and its alignment to the
metric depth (`alignment`). docs/human_track.md, docs/method.md.
"""
