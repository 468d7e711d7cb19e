"""AV2 scenarios to streaming shards: read once, store once, cut windows by slicing."""
