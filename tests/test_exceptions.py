import inspect

import hgrasp_torch.exceptions as exc


def test_every_exception_derives_from_the_single_root():
    classes = [c for _, c in inspect.getmembers(exc, inspect.isclass)
               if issubclass(c, BaseException) and c.__module__ == exc.__name__]
    assert len(classes) == len(exc.__all__)
    for c in classes:
        assert issubclass(c, exc.HGraspError), c


def test_input_errors_are_value_errors_and_asset_errors_file_errors():
    assert issubclass(exc.ShapeError, ValueError)
    assert issubclass(exc.ConfigError, ValueError)
    assert issubclass(exc.AssetError, FileNotFoundError)
