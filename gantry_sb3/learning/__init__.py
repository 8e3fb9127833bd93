"""Independent learning of one model per loader: threaded or alternating."""
