"""Maps, data and learning: records, the synthetic world, semantics, labels, model, training, evaluation."""
