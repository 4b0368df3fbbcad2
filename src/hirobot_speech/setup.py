from setuptools import find_packages, setup

package_name = "hirobot_speech"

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
    description="Speech for hirobot: offline speech-to-text for interjections and text-to-speech for the robot's utterances.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "speech_to_text = hirobot_speech.nodes:stt_main",
        "text_to_speech = hirobot_speech.nodes:tts_main",
        "microphone = hirobot_speech.nodes:microphone_main",
    ]},
)
