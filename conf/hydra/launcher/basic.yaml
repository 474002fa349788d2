# Default launcher: the jobs of a multirun (-m) one after the other in this process.
#   python -m psp.train -m +experiment=individual human=Duke,Ella hydra/launcher=basic
# (These files shadow the plugins' built-in configs of the same name, so every field is listed.)
_target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
