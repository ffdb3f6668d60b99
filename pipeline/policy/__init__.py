"""The SOL-Nav policy, shared by train (which builds and saves it) and eval, predict and the benchmarks
(which load it): the network and its PEFT wrapping (:mod:`.model`), prompt tokenization (:mod:`.encoding`),
the checkpoint API :class:`Policy` (:mod:`.checkpoint`, public as ``solnav.Policy``), the teacher-forced
metrics (:mod:`.metrics`) and the reading report (:mod:`.reads`)."""
