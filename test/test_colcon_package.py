"""The ament_python package builds with colcon and `ros2 run hotfloc_ros localiser` resolves."""

from __future__ import annotations

import subprocess

from conftest import installed_env


def test_colcon_layout(colcon_install):
    pkg = colcon_install / 'hotfloc_ros'
    assert (pkg / 'lib' / 'hotfloc_ros' / 'localiser').is_file()
    assert (pkg / 'lib' / 'hotfloc_ros' / 'hotfloc').is_file()
    marker = pkg / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'hotfloc_ros'
    assert marker.is_file()
    assert (pkg / 'share' / 'hotfloc_ros' / 'package.xml').is_file()
    assert (pkg / 'share' / 'hotfloc_ros' / 'config' / 'default.yaml').is_file()
    assert (pkg / 'share' / 'hotfloc_ros' / 'config' / 'localiser.yaml').is_file()


def test_installed_executables_answer_help(colcon_install):
    env = installed_env(colcon_install)
    lib = colcon_install / 'hotfloc_ros' / 'lib' / 'hotfloc_ros'
    for exe in ('localiser', 'hotfloc'):
        proc = subprocess.run([str(lib / exe), '--help'], env=env, capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        assert 'usage' in proc.stdout.lower()


def test_installed_package_resolves_share_dir(colcon_install):
    env = installed_env(colcon_install)
    code = ('from ament_index_python.packages import get_package_share_directory as g;'
            'print(g("hotfloc_ros"))')
    proc = subprocess.run(['python', '-c', code], env=env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(colcon_install / 'hotfloc_ros' / 'share' / 'hotfloc_ros')
