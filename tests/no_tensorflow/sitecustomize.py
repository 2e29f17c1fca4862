"""On PYTHONPATH, makes `import tensorflow` fail as it does where TensorFlow is not installed.

Used by tests/test_data_tensorflow_free.py to run the data pipeline in a process that cannot see the
TensorFlow of the test environment (find_spec answers None, so libraries that probe for it see no TF).
"""
import importlib.machinery
import sys


class _WithoutTensorFlow(importlib.machinery.PathFinder):
    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name == "tensorflow" or name.startswith("tensorflow."):
            return None
        return importlib.machinery.PathFinder.find_spec(name, path, target)


sys.meta_path[:] = [_WithoutTensorFlow if finder is importlib.machinery.PathFinder else finder
                    for finder in sys.meta_path]
