"""The dataset cache on disk (cache.py): shards, meta.json, ownership, build locks and the one writer, below
data.py, which gives the files their meaning."""
