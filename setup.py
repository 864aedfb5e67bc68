"""ament_python package hotfloc_ros (also installable with `pip install -e .`)."""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = 'hotfloc_ros'
HERE = Path(__file__).resolve().parent


def share_files(folder: str) -> list[tuple[str, list[str]]]:
    """data_files entries installing ``folder`` (recursively) under share/hotfloc_ros/."""
    out = []
    if not (HERE / folder).is_dir():
        return out
    for d in sorted(p for p in (HERE / folder).rglob('*') if p.is_dir()) + [HERE / folder]:
        files = [str(f.relative_to(HERE)) for f in d.iterdir() if f.is_file()]
        if files:
            out.append((f'share/{PACKAGE}/{d.relative_to(HERE)}', files))
    return out


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['hotfloc_core', 'hotfloc_core.*', 'hotfloc_ros',
                                    'hotfloc_ros.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        *share_files('config'),
        *share_files('weights'),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='hotfloc_ros maintainers',
    maintainer_email='maintainers@hotfloc.invalid',
    description='Global LiDAR localisation in prior maps (HOTFLoc++) for ROS 2.',
    license='BSD-3-Clause',
    python_requires='>=3.10',
    entry_points={
        'console_scripts': [
            'localiser = hotfloc_ros.localiser_node:main',
            'hotfloc = hotfloc_ros.cli:main',
        ],
    },
)
