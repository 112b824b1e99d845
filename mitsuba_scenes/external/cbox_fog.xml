<?xml version="1.0" encoding="utf-8"?>
<!-- Mitsuba's Cornell box, taken from the Mitsuba 3 documentation scenes:
     mitsuba-renderer/mitsuba-data, docs/scenes/variants_cbox_rgb.xml, with its meshes
     common/meshes/cbox/*.obj copied into meshes/cbox/ (commit e6bca56ee7cd1b6c6dccadeaf4b4af02cd0f7d9e).
     Changed for epi_scatter, each marked "epi_scatter:" below: a fog (the sensor's medium),
     a spot light under the ceiling instead of the area light (the luminaire stays, unlit:
     it covers a second face of the ceiling mesh, coplanar with the ceiling, which flickers),
     the integrator volpath with max_depth 2, the film $res square (default 256).
     Switch to the epipolar algorithm by the integrator line alone:
         <integrator type="epipolar"/>
     Checked against the oracle and volpath (reports/external_cbox_fog_256.json):
         python mitsuba_scenes/external/check.py --res 256 --spp 512 -o reports/external_cbox_fog_256.json -->
<scene version="3.0.0">
    <!-- epi_scatter: the meshes are next to this file (was <path value="../../common"/>) -->

    <default name="spp" value="256"/>
    <default name="max_depth" value="2"/>  <!-- epi_scatter: was 6 -->
    <default name="res" value="256"/>      <!-- epi_scatter: added -->

    <!-- <integrator type="direct"/> -->
    <!-- epi_scatter: was path; volpath at max_depth 2 is single scattering, what epipolar renders -->
    <integrator type="volpath">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <!-- epi_scatter: added, the fog that fills the scene -->
    <medium type="homogeneous" id="fog">
        <rgb name="sigma_t" value="1, 1, 1"/>
        <float name="scale" value="0.0006"/>
        <rgb name="albedo" value="0.8, 0.8, 0.8"/>
        <phase type="isotropic"/>
    </medium>

    <sensor type="perspective">
        <string name="fov_axis" value="smaller"/>
        <float name="near_clip" value="10"/>
        <float name="far_clip" value="2800"/>
        <float name="focus_distance" value="1000"/>
        <float name="fov" value="39.3077"/>
        <transform name="to_world">
            <lookat origin="278, 273, -800"
                    target="278, 273, -799"
                    up    ="  0,   1,    0"/>
        </transform>
        <sampler type="independent">  <!-- ldsampler -->
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>   <!-- epi_scatter: was 500 -->
            <integer name="height" value="$res"/>  <!-- epi_scatter: was 500 -->
            <rfilter type="box"/>
            <string name="pixel_format" value="rgb"/>
        </film>
        <ref id="fog" name="medium"/>  <!-- epi_scatter: added -->
    </sensor>

    <bsdf type="diffuse" id="box">
        <spectrum name="reflectance" value="400:0.343, 404:0.445, 408:0.551, 412:0.624, 416:0.665, 420:0.687, 424:0.708, 428:0.723, 432:0.715, 436:0.71, 440:0.745, 444:0.758, 448:0.739, 452:0.767, 456:0.777, 460:0.765, 464:0.751, 468:0.745, 472:0.748, 476:0.729, 480:0.745, 484:0.757, 488:0.753, 492:0.75, 496:0.746, 500:0.747, 504:0.735, 508:0.732, 512:0.739, 516:0.734, 520:0.725, 524:0.721, 528:0.733, 532:0.725, 536:0.732, 540:0.743, 544:0.744, 548:0.748, 552:0.728, 556:0.716, 560:0.733, 564:0.726, 568:0.713, 572:0.74, 576:0.754, 580:0.764, 584:0.752, 588:0.736, 592:0.734, 596:0.741, 600:0.74, 604:0.732, 608:0.745, 612:0.755, 616:0.751, 620:0.744, 624:0.731, 628:0.733, 632:0.744, 636:0.731, 640:0.712, 644:0.708, 648:0.729, 652:0.73, 656:0.727, 660:0.707, 664:0.703, 668:0.729, 672:0.75, 676:0.76, 680:0.751, 684:0.739, 688:0.724, 692:0.73, 696:0.74, 700:0.737"/>
    </bsdf>
    <bsdf type="diffuse" id="white">
        <spectrum name="reflectance" value="400:0.343, 404:0.445, 408:0.551, 412:0.624, 416:0.665, 420:0.687, 424:0.708, 428:0.723, 432:0.715, 436:0.71, 440:0.745, 444:0.758, 448:0.739, 452:0.767, 456:0.777, 460:0.765, 464:0.751, 468:0.745, 472:0.748, 476:0.729, 480:0.745, 484:0.757, 488:0.753, 492:0.75, 496:0.746, 500:0.747, 504:0.735, 508:0.732, 512:0.739, 516:0.734, 520:0.725, 524:0.721, 528:0.733, 532:0.725, 536:0.732, 540:0.743, 544:0.744, 548:0.748, 552:0.728, 556:0.716, 560:0.733, 564:0.726, 568:0.713, 572:0.74, 576:0.754, 580:0.764, 584:0.752, 588:0.736, 592:0.734, 596:0.741, 600:0.74, 604:0.732, 608:0.745, 612:0.755, 616:0.751, 620:0.744, 624:0.731, 628:0.733, 632:0.744, 636:0.731, 640:0.712, 644:0.708, 648:0.729, 652:0.73, 656:0.727, 660:0.707, 664:0.703, 668:0.729, 672:0.75, 676:0.76, 680:0.751, 684:0.739, 688:0.724, 692:0.73, 696:0.74, 700:0.737"/>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <spectrum name="reflectance" value="400:0.04, 404:0.046, 408:0.048, 412:0.053, 416:0.049, 420:0.05, 424:0.053, 428:0.055, 432:0.057, 436:0.056, 440:0.059, 444:0.057, 448:0.061, 452:0.061, 456:0.06, 460:0.062, 464:0.062, 468:0.062, 472:0.061, 476:0.062, 480:0.06, 484:0.059, 488:0.057, 492:0.058, 496:0.058, 500:0.058, 504:0.056, 508:0.055, 512:0.056, 516:0.059, 520:0.057, 524:0.055, 528:0.059, 532:0.059, 536:0.058, 540:0.059, 544:0.061, 548:0.061, 552:0.063, 556:0.063, 560:0.067, 564:0.068, 568:0.072, 572:0.08, 576:0.09, 580:0.099, 584:0.124, 588:0.154, 592:0.192, 596:0.255, 600:0.287, 604:0.349, 608:0.402, 612:0.443, 616:0.487, 620:0.513, 624:0.558, 628:0.584, 632:0.62, 636:0.606, 640:0.609, 644:0.651, 648:0.612, 652:0.61, 656:0.65, 660:0.638, 664:0.627, 668:0.62, 672:0.63, 676:0.628, 680:0.642, 684:0.639, 688:0.657, 692:0.639, 696:0.635, 700:0.642"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <spectrum name="reflectance" value="400:0.092, 404:0.096, 408:0.098, 412:0.097, 416:0.098, 420:0.095, 424:0.095, 428:0.097, 432:0.095, 436:0.094, 440:0.097, 444:0.098, 448:0.096, 452:0.101, 456:0.103, 460:0.104, 464:0.107, 468:0.109, 472:0.112, 476:0.115, 480:0.125, 484:0.14, 488:0.16, 492:0.187, 496:0.229, 500:0.285, 504:0.343, 508:0.39, 512:0.435, 516:0.464, 520:0.472, 524:0.476, 528:0.481, 532:0.462, 536:0.447, 540:0.441, 544:0.426, 548:0.406, 552:0.373, 556:0.347, 560:0.337, 564:0.314, 568:0.285, 572:0.277, 576:0.266, 580:0.25, 584:0.23, 588:0.207, 592:0.186, 596:0.171, 600:0.16, 604:0.148, 608:0.141, 612:0.136, 616:0.13, 620:0.126, 624:0.123, 628:0.121, 632:0.122, 636:0.119, 640:0.114, 644:0.115, 648:0.117, 652:0.117, 656:0.118, 660:0.12, 664:0.122, 668:0.128, 672:0.132, 676:0.139, 680:0.144, 684:0.146, 688:0.15, 692:0.152, 696:0.157, 700:0.159"/>
    </bsdf>
    <bsdf type="diffuse" id="light">
        <spectrum name="reflectance" value="400:0.78, 500:0.78, 600:0.78, 700:0.78"/>
    </bsdf>

    <shape type="obj">
        <string name="filename" value="meshes/cbox/luminaire.obj"/>
        <transform name="to_world">
            <translate x="0" y="-0.5" z="0"/>
        </transform>
        <ref id="light"/>
        <!-- epi_scatter: its area emitter removed (<ref id="area-emitter"/>) -->
    </shape>
    <shape type="obj">
        <string name="filename" value="meshes/cbox/floor.obj"/>
        <ref id="white"/>
    </shape>
    <shape type="obj">
        <string name="filename" value="meshes/cbox/ceiling.obj"/>
        <ref id="white"/>
    </shape>
    <shape type="obj">
        <string name="filename" value="meshes/cbox/back.obj"/>
        <ref id="white"/>
    </shape>
    <shape type="obj">
        <string name="filename" value="meshes/cbox/greenwall.obj"/>
        <ref id="green"/>
    </shape>
    <shape type="obj">
        <string name="filename" value="meshes/cbox/redwall.obj"/>
        <ref id="red"/>
    </shape>
    <shape type="obj">
        <string name="filename" value="meshes/cbox/smallbox.obj"/>
        <ref id="box"/>
    </shape>
    <shape type="obj">
        <string name="filename" value="meshes/cbox/largebox.obj"/>
        <ref id="box"/>
    </shape>

    <!-- epi_scatter: was <emitter type="area" id="area-emitter"> on the luminaire; a spot light
         of its colour (4 times the luminaire's radiance times its area, 130 x 105) near the
         back wall under the ceiling, aimed at the floor in front of the boxes -->
    <emitter type="spot" id="lamp">
        <spectrum name="intensity" value="400:0, 500:436800, 600:851760, 700:1004640"/>
        <float name="cutoff_angle" value="70"/>
        <float name="beam_width" value="50"/>
        <transform name="to_world">
            <lookat origin="278, 530, 530" target="278, 0, 100" up="0, 0, 1"/>
        </transform>
    </emitter>
</scene>
