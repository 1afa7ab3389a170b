"""ONNX export of trained graph models (``vpr-export``); filled in by the export issue."""
