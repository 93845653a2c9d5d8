"""The object track: metric scale of a normalised template (`scale_search`) and the choice of one
pose hypothesis per frame through occlusions (`selection`). docs/object_track.md, docs/method.md.
"""
