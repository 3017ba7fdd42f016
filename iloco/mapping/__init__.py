"""The dense map: TSDF fusion of the keyframes' depth, its exports and its checks."""
