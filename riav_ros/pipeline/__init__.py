"""The depth pipeline shared by the live node and replay: parameters, keyframes, model backend, inference worker."""
