"""`rsdfm benchmark`: every method of the paper's comparison trained and evaluated on the same spine.

A suite (:mod:`rsdfm.benchmark.suite`, YAML in ``rsdfm/benchmark/suites``) names a run config, a
training budget, seeds and the cells to run: the methods of Tables I–III, the GBG × HLFDC ablation
(Table IV), the HLFDC window sweep (Table V) and the wire choices of the RS-DFM model (Table VI). Each
cell (:mod:`rsdfm.benchmark.cells`) is one training run plus its evaluation, kept under a hash of its
config so that a suite resumes where it stopped and skips what is done. :mod:`rsdfm.benchmark.report`
turns the cells' results into ``benchmark.json``, ``benchmark.md`` and the bandwidth–accuracy figure.
"""
