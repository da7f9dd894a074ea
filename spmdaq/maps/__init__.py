"""Broadband viscoelastic maps: a spectrum per pixel (issue 11).

- `grid`: the pixel grid (pixel centres in the site's own x, y; raster order).
- `store`: the append-only per-pixel map record (HDF5, one preallocated row per pixel, a done
  mask, flushed per pixel; survives kill -9 and resumes with every pixel exactly once).
- `acquire`: `spmdaq map` end to end (the plan is `spmdaq.plans.map`).
- `analysis`: per-pixel analysis (the single-point analysis, called per pixel) on Dask.
- `phases`: two-phase labelling and per-phase median J(t).
- `plots`: heat maps with scale and colour bars, J(t) of selected pixels.
"""
