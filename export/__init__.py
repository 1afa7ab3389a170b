"""ONNX export of trained models and the shipped defaults: ``exporter`` (``vpr-export``, graph models, and
the dispatch by checkpoint format), ``segmenter`` (segmenters), ``onnx_file`` (what both share),
``calibrate`` (``vpr-calibrate``, the verified-match confidence) and ``recipe`` (``vpr-recipe``)."""
