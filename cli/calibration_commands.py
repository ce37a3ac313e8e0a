"""`edgepose calibration convert`: a calibration file in any supported format to another, optionally fitted to
the videos it is used with."""
import sys

from .errors import CliError


def register(subparsers) -> None:
    calibration = subparsers.add_parser("calibration", help="calibration files")
    calibration_sub = calibration.add_subparsers(dest="calibration_command", metavar="ACTION")
    calibration_sub.required = True
    convert = calibration_sub.add_parser(
        "convert", help="convert a calibration (TOML, JSON/YAML, Shelf/Campus, Qualisys .qca.txt) to TOML/JSON/YAML",
        description="Reads IN in any format `load_calibration` knows and writes OUT by its extension. With "
                    "--videos, every camera whose video has another size is taken as seen in that video: its "
                    "images scaled uniformly to fit and centred (what a re-encode to another size does; the "
                    "Pose2Sim demo's cam01 and cam02 are 1088 x 1920 images scaled to 1080 wide and padded by "
                    "7 px top and bottom).")
    convert.add_argument("input", metavar="IN", help="calibration file to read")
    convert.add_argument("output", metavar="OUT", help="calibration file to write (.toml, .json, .yaml)")
    convert.add_argument("--videos", metavar="DIR", help="one video per camera (cam01.mp4 -> cam_01): fit each "
                         "camera to its video's size")
    convert.set_defaults(func=convert_command)


def convert_command(args) -> int:
    from edgepose.proto.calibration import fitted_to_frame, load_calibration, save_calibration
    try:
        cameras = load_calibration(args.input)
        if args.videos:
            from edgepose.backend.video_replay import find_videos
            videos = find_videos(args.videos, [c.name for c in cameras])
            fitted = []
            for camera in cameras:
                video = videos.get(camera.name)
                if video is not None and tuple(video.size) != tuple(camera.size):
                    print(f"camera {camera.name}: {camera.size[0]}x{camera.size[1]} fitted to {video.path} "
                          f"({video.size[0]}x{video.size[1]})", file=sys.stderr)
                    camera = fitted_to_frame(camera, video.size)
                fitted.append(camera)
            cameras = fitted
    except (ValueError, OSError) as error:
        raise CliError(str(error)) from None
    try:
        save_calibration(args.output, cameras)
    except OSError as error:
        raise CliError(f"OUT {args.output}: cannot write it ({error.strerror}); pick a writable path") from None
    except ValueError as error:
        raise CliError(str(error)) from None
    print(f"{args.input} -> {args.output} ({len(cameras)} cameras)", file=sys.stderr)
    return 0
