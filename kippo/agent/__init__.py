"""A trained agent, outside its training: evaluate (kippo eval), policy (kippo.load_policy: the
policy on raw observations, predict), onnx_export (kippo export --onnx), publish (kippo zoo
--add / --reevaluate: into the shipped zoo, evaluated). Above kippo.checkpoint, which it reads;
beside kippo.training, which it does not need."""
