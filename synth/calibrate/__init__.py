"""Tools that study real captures against the sensor models (above the physics, the renderer and
the dataset reader): ``synth sensor-report`` (:mod:`synth.calibrate.report`: the model on
calibration targets against the published envelope) and ``synth sensor-fit``
(:mod:`synth.calibrate.fit`, with :mod:`~synth.calibrate.fit_edges` and
:mod:`~synth.calibrate.fit_ir`: the model's parameters from real depth + IR frames)."""
