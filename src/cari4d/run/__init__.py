"""Running the method on a sequence: config composition (`config`), the stage wrappers
(`stages`), the runner with its keyed stage cache (`runner`, `cache`, `cache_codec`), the output
folder lock (`output_folder`) and per-stage measurements (`resources`). docs/architecture.md.
"""
