"""Learning code shared by the sims: small, readable functions named as in the papers."""
