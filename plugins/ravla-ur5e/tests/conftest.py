import pytest


@pytest.fixture(scope="session")
def emb():
    from ravla_ur5e.embodiment import UR5e

    return UR5e(UR5e.Options(image_size=64))
