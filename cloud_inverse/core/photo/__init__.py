"""Photograph analysis (paper §4.1): loading, the sky region, the cloud mask, the sky
behind the clouds (Laplace fill), c_in and the cloud histogram."""
