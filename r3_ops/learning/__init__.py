"""Tracks to metric tables (REFERENCE §6-§8).

- :mod:`~r3_ops.learning.features`: ``build_features`` (the padded 33-d state and 2-d action per
  frame), ``sample_arrays`` (windows of a protocol's split), ``tracker_warmup``.
- :mod:`~r3_ops.learning.models`: ``train_models`` / ``train_protocols`` (MDNs, VAEs, the
  ensemble and the classical detectors), ``ModelSet``, ``pack_model_sets`` /
  ``unpack_model_sets``; :mod:`~r3_ops.learning.classical`: ``ClassicalDetectors``;
  :mod:`~r3_ops.learning.mixture_kernel`: ``mixture_nll`` (the MDN loss and its gradient),
  ``sigma_parts``, ``mdn_step`` (the MDNs' compiled step, single and ensemble);
  :mod:`~r3_ops.learning.autoencoder_kernel`: the VAE's; :mod:`~r3_ops.learning.mkl_kernel`:
  ``gemm`` and the vector exponential and logarithm they call (torch's MKL);
  :mod:`~r3_ops.learning.adam_kernel`: ``adam_step``.
- :mod:`~r3_ops.learning.uncertainty`: ``mixture_scores``, ``ensemble_disagreement``,
  ``ensemble_mixture_scores``, ``reconstruction_error``, ``rank_fusion``, ``trailing_mean``.
- :mod:`~r3_ops.learning.scores`: ``score_frames`` (every score of the test frames).
- :mod:`~r3_ops.learning.metrics`: ``metric_table``, ``format_table``;
  :mod:`~r3_ops.learning.bootstrap`: ``bootstrap_cells`` (scenario-level intervals),
  ``format_cells``; :mod:`~r3_ops.learning.plots`: ``roc_png``, ``training_curves_png``.
- :mod:`~r3_ops.learning.published`: the authors' code re-implemented (``train_published``,
  ``score_published``, ``paper_comparison``); :mod:`~r3_ops.learning.paper_report`.
- :mod:`~r3_ops.learning.nuisance`: ``nuisance_features``, ``leakage_auroc``, ``nuisance_table``.
"""
