"""Proofs: bound propagation through the network (`certify`)."""
