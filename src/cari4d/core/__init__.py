"""The bottom layer: data types and conventions (`types`), errors (`errors`), atomic files (`files`),
the console's native output (`console`).

Imports nothing else of cari4d; everything else may import it.
"""
