"""The simulated world: procedural objects, the object catalogue (fixed train/test split), a
PyBullet table-top world with an RGB-D camera, the sensor model, and the `synth` presets that
write BOP-format datasets."""
