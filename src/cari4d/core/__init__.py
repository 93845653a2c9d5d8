"""The bottom layer: data types and conventions (`types`), errors (`errors`), atomic files (`files`).

Imports nothing else of cari4d; everything else may import it.
"""
