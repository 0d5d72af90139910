//! commonfate learner: network, training, ONNX export, runtime, evaluation (filled in by the model issue).
