"""The whole design flow of a problem, stage by stage, into one report: ``studio run``.

Stages, in order (each one's result is cached by the hash of its inputs, see
:mod:`studio.flow.cache`):

1. ``record``: the measured record named by the problem's ``[identification] record``, split into
   a fitting part and a validation part; or two synthetic records (fit and validation, distinct
   seeds) made by driving the problem's stage, open loop and through its I/O chain, with the
   ``[identification] excitation`` voltage;
2. ``identify-lsq`` and ``identify-pso``: the ``[identification] fit`` parameters estimated by
   least squares (:class:`studio.identify.lsq.LeastSquares`) and by the thesis' particle swarm
   (:class:`studio.optim.pso.ParticleSwarm`) on the same record, from the same box;
3. ``tune:<controller>``: each controller tuned robustly over the problem's variation scenarios
   (:func:`studio.tune.tuner.tune`), the IMC family with filter order 2 by default;
4. ``simulate:<controller>``: the tuned controller's nominal response over the full horizon
   (CSV time series), its tracking metrics and its linearised loop (sensitivity S and
   complementary sensitivity T);
4b. ``learn:ilc``, when ``[flow] controllers`` names ``"ilc"``: iterative learning of every
   scenario's voltage table over ``[flow] ilc_trials`` trials on the table host ``ilc_base``
   (:mod:`studio.flow.learning`), its last trial written as the controllers' series are and its
   tables as ``ilc/``;
5. ``codegen-best`` and ``codegen-dsp``: C export and verification of the best controller (the
   lowest worst-case RMS error over the scenarios, among those within the saturation limit) and of
   the feedforward the thesis ran on its DSP, checked on the thesis' DSP trajectory
   ``xd = 1e-4 sin(pi t / 4)``;
6. the report (not cached): ``REPORT.md``, ``report.html``, ``results.json``, ``manifest.json``,
   ``timeseries/*.csv``, ``identification/*.csv``, ``figures/*.png`` and ``c/``, written into a
   temporary directory and renamed into place (:class:`studio.outputs.StagedDirectory`).

Settings
--------
Everything heavy is a field of :class:`~studio.flow.options.FlowOptions`;
:meth:`~studio.flow.options.FlowOptions.from_problem` takes the defaults and overrides them with
the problem's ``[flow]`` table, which is where a reduced problem such as ``problems/tiny.toml``
makes the flow light.  The identification record is made by
:func:`studio.identify.synthetic.synthetic_record` (the record ``studio datagen`` writes).

Controllers are designed on the problem's nominal model; the identification stages estimate the
model from the record and report how close each method gets, they do not replace it.
"""
