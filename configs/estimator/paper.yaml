# The paper's best setting (Table 2, first row): functional consistency + object recognition.
# Needs object masks: --oracle, or --objects-model with a model.
method: function
weights: {w1: 1.0, w2: 5.0, w3: 1.0}
