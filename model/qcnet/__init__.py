"""QCNet (Zhou et al., CVPR 2023), the first base network: the reference's architecture and
checkpoint layout."""
