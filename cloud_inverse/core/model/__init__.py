"""The runtime model: images composed from precomputed terms and parameters (eqs. 3–9,
``compose``) and the histogram objectives that compare them with a photograph (eq. 2)."""
