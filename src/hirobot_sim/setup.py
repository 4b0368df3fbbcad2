from setuptools import find_packages, setup

package_name = "hirobot_sim"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="hirobot developers",
    maintainer_email="dev@hirobot.invalid",
    description="MuJoCo worlds of the three Hi Robot domains, the scripted expert, task scoring, and the robot bridge node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "robot_bridge = hirobot_sim.bridge:main",
            "demos = hirobot_sim.tools:main",
        ],
    },
)
