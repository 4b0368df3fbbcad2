from glob import glob

from setuptools import find_packages, setup

package_name = "hirobot_bringup"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*")),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="hirobot developers",
    maintainer_email="dev@hirobot.invalid",
    description="Launcher, CLI, bag recorder/player and console of the hirobot graph.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "hirobot = hirobot_bringup.cli:main",
            "bag_recorder = hirobot_bringup.recorder:main",
            "bag_player = hirobot_bringup.player:main",
            "console = hirobot_bringup.console:main",
        ],
    },
)
