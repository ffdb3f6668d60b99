"""``pipeline demo``: synthetic MP3D-format houses and R2R-CE / RxR-CE format episodes, the embedded
default input and the test fixture (:func:`pipeline.demo.generate.generate`). A fixture generator, not a
simulator: it uses the mesh backend (:mod:`pipeline.sim`) to plan and check its paths."""
