"""One-off diagnostics: what the network and PnP do with controlled perturbations and flows, a simulator preview."""
