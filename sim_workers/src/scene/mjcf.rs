//! A scene as MJCF text: the table, the robot, the fixtures, the objects, the spill, the
//! human hand and forearm, the actuators. Every scene writes the same bodies, geoms and
//! textures, with its own numbers.

use std::fmt::Write as _;

use super::*;

impl SceneSpec {
    /// The scene as MJCF text.
    // Over 80 lines: the MJCF document written top to bottom, one element after another.
    pub fn to_mjcf(&self) -> String {
        let mut x = String::with_capacity(24 * 1024);
        let t = self.table_rgb;
        let l = self.light;
        let _ = write!(
            x,
            r#"<mujoco model="gen2act_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <global offwidth="224" offheight="224" fovy="{fovy}"/>
    <quality shadowsize="2048" offsamples="0"/>
    <map znear="0.01" zfar="20"/>
    <headlight ambient="0.32 0.32 0.32" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="table_tex" type="2d" builtin="checker" width="64" height="64" rgb1="{t00} {t01} {t02}" rgb2="{t10} {t11} {t12}"/>
    <material name="table_mat" texture="table_tex" texrepeat="6 4" specular="0.1" shininess="0.2"/>
    <!-- Objects are speckled, as real ones are textured: point trackers need texture. -->
    <texture name="obj_tex" type="cube" builtin="checker" width="8" height="8" rgb1="1 1 1" rgb2="0.7 0.7 0.7" mark="random" random="0.25" markrgb="0.25 0.25 0.25"/>
{obj_assets}  </asset>
  <default>
    <geom friction="1.0 0.01 0.001" solref="0.01 1"/>
    <default class="arm">
      <geom contype="2" conaffinity="1" rgba="0.78 0.79 0.81 1" condim="3"/>
      <joint damping="4" armature="0.05"/>
    </default>
    <default class="finger">
      <geom contype="2" conaffinity="1" rgba="0.2 0.2 0.22 1" condim="4" friction="1.6 0.02 0.002"/>
    </default>
    <default class="obj">
      <!-- Low friction with the table (MuJoCo takes the larger of two geoms' values), so a
           pushed can slides rather than tips; the fingers' high friction still holds a grasp. -->
      <geom contype="1" conaffinity="1" condim="4" friction="0.5 0.01 0.001"/>
    </default>
    <default class="fixture">
      <geom contype="1" conaffinity="1" rgba="0.85 0.84 0.80 1"/>
    </default>
    <default class="decor">
      <geom contype="0" conaffinity="0"/>
    </default>
    <!-- An object parked off the table touches nothing and floats (its body compensates
         gravity): the solver spends nothing on it. -->
    <default class="parked">
      <geom contype="0" conaffinity="0"/>
    </default>
  </default>
  <worldbody>
    <light name="key" pos="{lx} {ly} {lz}" dir="{ldx} {ldy} {ldz}" diffuse="{l} {l} {l}" specular="0.1 0.1 0.1" castshadow="true"/>
    <camera name="front" pos="{cx} {cy} {cz}" xyaxes="1 0 0 0 0.7614 0.6483" fovy="{fovy}"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 {floor}" rgba="0.35 0.36 0.38 1"/>
    <geom name="wall" class="decor" type="box" size="2 0.02 1.2" pos="0 0.9 0.2" rgba="0.70 0.72 0.75 1"/>
    <geom name="table" type="box" size="0.45 0.3 0.02" pos="0 0 -0.02" material="table_mat" friction="0.5 0.005 0.0001"/>
    <geom name="table_leg" class="decor" type="box" size="0.4 0.25 0.36" pos="0 0 -0.39" rgba="0.3 0.25 0.2 1"/>
    <geom name="mat" class="decor" type="box" size="{mh} {mh} 0.0015" pos="{mx} {my} 0.0015" rgba="0.20 0.62 0.28 1"/>
"#,
            dt = self.timestep,
            obj_assets = self.objects.iter().fold(String::new(), |mut a, o| {
                let _ = writeln!(
                    a,
                    r#"    <material name="{}" texture="obj_tex" rgba="{} {} {} 1" specular="0.2"/>"#,
                    o.material_name(),
                    f3(o.rgb[0]),
                    f3(o.rgb[1]),
                    f3(o.rgb[2])
                );
                a
            }),
            fovy = CAMERA_FOVY_DEG,
            t00 = f3(t[0][0]),
            t01 = f3(t[0][1]),
            t02 = f3(t[0][2]),
            t10 = f3(t[1][0]),
            t11 = f3(t[1][1]),
            t12 = f3(t[1][2]),
            lx = f5(self.light_pos[0]),
            ly = f5(self.light_pos[1]),
            lz = f5(self.light_pos[2]),
            ldx = f5(-self.light_pos[0]),
            ldy = f5(-self.light_pos[1]),
            ldz = f5(-self.light_pos[2]),
            l = f3(l),
            cx = CAMERA_POS[0],
            cy = CAMERA_POS[1],
            cz = CAMERA_POS[2],
            floor = FLOOR_Z,
            mh = MAT_HALF,
            mx = f5(self.mat[0]),
            my = f5(self.mat[1]),
        );
        self.write_robot(&mut x);
        self.write_fixtures(&mut x);
        for o in &self.objects {
            write_object(&mut x, o);
        }
        self.write_spill(&mut x);
        write_human(&mut x);
        x.push_str("  </worldbody>\n");
        write_actuators(&mut x);
        x.push_str("</mujoco>\n");
        x
    }

    fn write_robot(&self, x: &mut String) {
        let [bx, by, bz] = ROBOT_BASE;
        let _ = write!(
            x,
            r#"    <body name="robot" pos="{bx} {by} {bz}">
      <geom name="pedestal" class="decor" type="cylinder" size="0.07 0.485" pos="0 0 -0.265" rgba="0.25 0.26 0.28 1"/>
      <body name="link1" pos="0 0 0.22" childclass="arm" gravcomp="1">
        <joint name="j1" axis="0 0 1" range="-3.4 3.4"/>
        <geom type="cylinder" size="0.06 0.03"/>
        <body name="link2" pos="0 0 0.04" gravcomp="1">
          <joint name="j2" axis="-1 0 0" range="-2.0 2.0"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.5" size="0.035"/>
          <body name="link3" pos="0 0 0.5" gravcomp="1">
            <joint name="j3" axis="-1 0 0" range="-2.8 2.8"/>
            <geom type="capsule" fromto="0 0 0 0 0 0.45" size="0.03"/>
            <body name="link4" pos="0 0 0.45" gravcomp="1">
              <joint name="j4" axis="-1 0 0" range="-2.6 2.6"/>
              <geom type="capsule" fromto="0 0 0 0 0 0.05" size="0.026"/>
              <body name="hand" pos="0 0 0.065" gravcomp="1">
                <joint name="j5" axis="0 0 1" range="-3.6 3.6"/>
                <geom name="palm" type="box" size="0.055 0.022 0.014" pos="0 0 0.016" rgba="0.3 0.3 0.33 1"/>
                <site name="ee" pos="0 0 0.085" size="0.004" group="5"/>
                <body name="finger_l" pos="0 0 0.07" gravcomp="1">
                  <joint name="finger_l" type="slide" axis="-1 0 0" range="0 {fo}" damping="1" armature="0.01"/>
                  <geom name="finger_l" class="finger" type="box" size="0.006 0.012 0.04" pos="-0.006 0 0"/>
                </body>
                <body name="finger_r" pos="0 0 0.07" gravcomp="1">
                  <joint name="finger_r" type="slide" axis="1 0 0" range="0 {fo}" damping="1" armature="0.01"/>
                  <geom name="finger_r" class="finger" type="box" size="0.006 0.012 0.04" pos="0.006 0 0"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
"#,
            fo = FINGER_OPEN
        );
    }

    fn write_fixtures(&self, x: &mut String) {
        let f = &self.fixtures;
        let d = FIXTURE_DEPTH / 2.0;
        // Drawer unit: a hollow box open at the front, the drawer slides out along -y.
        let [dx, dy] = [f5(f.drawer[0]), f5(f.drawer[1])];
        let _ = write!(
            x,
            r#"    <body name="drawer_unit" pos="{dx} {dy} 0">
      <geom class="fixture" type="box" size="0.11 {d} 0.006" pos="0 0 0.006"/>
      <geom class="fixture" type="box" size="0.11 {d} 0.006" pos="0 0 0.114"/>
      <geom class="fixture" type="box" size="0.006 {d} 0.06" pos="-0.104 0 0.06"/>
      <geom class="fixture" type="box" size="0.006 {d} 0.06" pos="0.104 0 0.06"/>
      <geom class="fixture" type="box" size="0.11 0.006 0.06" pos="0 {back} 0.06"/>
      <body name="drawer" pos="0 0 0">
        <joint name="drawer" type="slide" axis="0 -1 0" range="0 {dt}" damping="6" frictionloss="0.3"/>
        <geom name="drawer_front" class="fixture" type="box" size="0.096 0.006 0.045" pos="0 {front} 0.06" rgba="0.55 0.38 0.25 1"/>
        <geom class="fixture" type="box" size="0.094 {inner} 0.004" pos="0 0.002 0.018" rgba="0.55 0.38 0.25 1"/>
        <geom class="fixture" type="box" size="0.004 {inner} 0.025" pos="-0.09 0.002 0.045" rgba="0.55 0.38 0.25 1"/>
        <geom class="fixture" type="box" size="0.004 {inner} 0.025" pos="0.09 0.002 0.045" rgba="0.55 0.38 0.25 1"/>
        <geom class="fixture" type="box" size="0.094 0.004 0.025" pos="0 {dback} 0.045" rgba="0.55 0.38 0.25 1"/>
        <geom name="drawer_handle" class="fixture" type="capsule" fromto="-0.04 {hy} 0.06 0.04 {hy} 0.06" size="0.008" rgba="0.2 0.2 0.2 1"/>
        <geom class="fixture" type="box" size="0.005 {so} 0.005" pos="-0.04 {sy} 0.06" rgba="0.2 0.2 0.2 1"/>
        <geom class="fixture" type="box" size="0.005 {so} 0.005" pos="0.04 {sy} 0.06" rgba="0.2 0.2 0.2 1"/>
      </body>
    </body>
"#,
            back = f5(d - 0.006),
            dt = DRAWER_TRAVEL,
            front = f5(-d + 0.006),
            inner = f5(d - 0.012),
            dback = f5(d - 0.02),
            hy = f5(-d - HANDLE_STANDOFF),
            so = f5(HANDLE_STANDOFF / 2.0),
            sy = f5(-d - HANDLE_STANDOFF / 2.0),
        );
        // Cabinet with a door hinged on its left front edge, swinging towards the camera.
        let [cx, cy] = [f5(f.cabinet[0]), f5(f.cabinet[1])];
        let w = DOOR_WIDTH / 2.0;
        let _ = write!(
            x,
            r#"    <body name="cabinet" pos="{cx} {cy} 0">
      <geom class="fixture" type="box" size="{w} {d} 0.006" pos="0 0 0.006"/>
      <geom class="fixture" type="box" size="{w} {d} 0.006" pos="0 0 0.174"/>
      <geom class="fixture" type="box" size="0.006 {d} 0.09" pos="{lw} 0 0.09"/>
      <geom class="fixture" type="box" size="0.006 {d} 0.09" pos="{rw} 0 0.09"/>
      <geom class="fixture" type="box" size="{w} 0.006 0.09" pos="0 {back} 0.09"/>
      <body name="door" pos="{hx} {hy} 0">
        <!-- 2 mm proud of the cabinet: static parents do not filter contacts with their children -->
        <joint name="door" type="hinge" axis="0 0 -1" range="0 {dt}" damping="0.15" frictionloss="0.02"/>
        <geom name="door_panel" class="fixture" type="box" size="{w} 0.006 0.084" pos="{w} -0.006 0.092" rgba="0.35 0.50 0.65 1"/>
        <geom name="door_handle" class="fixture" type="capsule" fromto="{hdx} {hdy} 0.05 {hdx} {hdy} 0.13" size="0.008" rgba="0.2 0.2 0.2 1"/>
        <geom class="fixture" type="box" size="0.005 {so} 0.005" pos="{hdx} {sy} 0.06" rgba="0.2 0.2 0.2 1"/>
        <geom class="fixture" type="box" size="0.005 {so} 0.005" pos="{hdx} {sy} 0.12" rgba="0.2 0.2 0.2 1"/>
      </body>
    </body>
"#,
            lw = f5(-w + 0.006),
            rw = f5(w - 0.006),
            back = f5(d - 0.006),
            hx = f5(-w),
            hy = f5(-d - 0.002),
            dt = DOOR_TRAVEL,
            hdx = f5(DOOR_WIDTH - 0.03),
            hdy = f5(-0.012 - HANDLE_STANDOFF),
            so = f5(HANDLE_STANDOFF / 2.0),
            sy = f5(-0.012 - HANDLE_STANDOFF / 2.0),
        );
        let [px, py] = [f5(f.button[0]), f5(f.button[1])];
        let _ = write!(
            x,
            r#"    <body name="button_base" pos="{px} {py} 0">
      <geom class="fixture" type="box" size="0.035 0.035 0.015" pos="0 0 0.015" rgba="0.25 0.25 0.28 1"/>
      <body name="button" pos="0 0 0.04">
        <joint name="button" type="slide" axis="0 0 1" range="-{bt} 0" stiffness="80" damping="1"/>
        <!-- The cap touches only the gripper (contype 0, conaffinity 2), so it can sink into its base. -->
        <geom name="button_cap" type="cylinder" size="0.02 0.01" contype="0" conaffinity="2" rgba="0.85 0.1 0.1 1"/>
      </body>
    </body>
"#,
            bt = BUTTON_TRAVEL
        );
    }

    fn write_spill(&self, x: &mut String) {
        // Cells are mocap bodies: a wiped cell is moved under the table, which needs no
        // model change, so the renderer's GL resources stay valid.
        let cells = self.spill_cells();
        let (hx, hy) = (SPILL_CELL.0 / 2.0, SPILL_CELL.1 / 2.0);
        let (nx, ny) = SPILL_CELLS;
        for i in 0..nx * ny {
            let (px, py, pz) = match cells.get(i) {
                Some(c) => (c[0], c[1], 0.0009),
                None => (PARK_X, -0.5 - 0.05 * i as f64, FLOOR_Z + 0.01),
            };
            let _ = writeln!(
                x,
                r#"    <body name="spill_{i}" mocap="true" pos="{} {} {pz}"><geom class="decor" type="box" size="{hx} {hy} 0.0009" rgba="0.42 0.26 0.10 1"/></body>"#,
                f5(px),
                f5(py)
            );
        }
    }
}

/// Where the human hand and forearm wait, out of the camera's view, when not in use.
pub const HUMAN_PARK: [f64; 3] = [-1.6, 0.6, -0.5];

/// A human hand and forearm (skin-coloured capsules and boxes), driven kinematically by
/// mocap by the human-video generator: a different embodiment from the robot. The hand's
/// frame origin is its grip point; the fingers and thumb hang below the palm around it.
fn write_human(x: &mut String) {
    let [px, py, pz] = HUMAN_PARK;
    let skin = "0.87 0.67 0.53 1";
    let _ = write!(
        x,
        r#"    <body name="human_hand" mocap="true" pos="{px} {py} {pz}">
      <geom name="human_palm" class="decor" type="box" size="0.042 0.046 0.013" pos="-0.012 0 0.04" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="0.03 -0.033 0.038 0.046 -0.036 0.0" size="0.0085" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="0.032 -0.011 0.038 0.05 -0.012 -0.004" size="0.009" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="0.032 0.011 0.038 0.05 0.012 -0.003" size="0.009" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="0.03 0.033 0.038 0.044 0.036 0.004" size="0.008" rgba="{skin}"/>
      <geom class="decor" type="capsule" fromto="-0.03 -0.05 0.034 -0.012 -0.042 -0.002" size="0.0095" rgba="{skin}"/>
    </body>
    <body name="human_forearm" mocap="true" pos="{px} {py} {pz}">
      <geom name="human_forearm" class="decor" type="capsule" fromto="0 0 0 0 0 0.26" size="0.03" rgba="{skin}"/>
      <geom name="human_sleeve" class="decor" type="capsule" fromto="0 0 0.24 0 0 0.5" size="0.038" rgba="0.25 0.35 0.55 1"/>
    </body>
"#
    );
}

/// One free object: its body and free joint, then its geoms by shape. Parked off the table,
/// it floats (its body compensates gravity) and its geoms collide with nothing.
// Over 80 lines: one MJCF body written top to bottom, one shape arm a geom list.
fn write_object(x: &mut String, o: &PlacedObject) {
    let (class, gravcomp) = if o.on_table { ("obj", "") } else { ("parked", r#" gravcomp="1""#) };
    let s = o.scale;
    // The colour is in the object's material (declared with the assets).
    let material = o.material_name();
    let (c, sn) = ((o.yaw / 2.0).cos(), (o.yaw / 2.0).sin());
    let _ = writeln!(
        x,
        r#"    <body name="{}" pos="{} {} {}" quat="{} 0 0 {}"{gravcomp}><freejoint name="{}"/>"#,
        o.body_name(),
        f5(o.pos[0]),
        f5(o.pos[1]),
        f5(o.pos[2]),
        f6(c),
        f6(sn),
        o.body_name()
    );
    let m = |v: f64| f5(v * s);
    match o.shape {
        Shape::Box => {
            let _ = writeln!(
                x,
                r#"      <geom class="{class}" type="box" size="{0} {0} {0}" material="{material}" density="900"/>"#,
                m(0.022)
            );
        }
        Shape::Cylinder => {
            let _ = writeln!(
                x,
                r#"      <geom class="{class}" type="cylinder" size="{} {}" material="{material}" density="450"/>"#,
                m(0.029),
                m(0.042)
            );
            let _ = writeln!(
                x,
                r#"      <geom class="decor" type="cylinder" size="{} {}" pos="0 0 {}" rgba="0.85 0.85 0.85 1"/>"#,
                m(0.0292),
                m(0.01),
                m(0.016)
            );
        }
        Shape::Mug => {
            let _ = writeln!(
                x,
                r#"      <geom class="{class}" type="cylinder" size="{} {}" material="{material}" density="500"/>"#,
                m(0.03),
                m(0.04)
            );
            let _ = writeln!(
                x,
                r#"      <geom class="{class}" type="box" size="{} {} {}" pos="{} 0 0" material="{material}" density="500"/>"#,
                m(0.005),
                m(0.007),
                m(0.026),
                m(0.05)
            );
            for z in [0.022, -0.022] {
                let _ = writeln!(
                    x,
                    r#"      <geom class="{class}" type="box" size="{} {} {}" pos="{} 0 {}" material="{material}" density="500"/>"#,
                    m(0.011),
                    m(0.007),
                    m(0.005),
                    m(0.04),
                    m(z)
                );
            }
        }
        Shape::Bowl => {
            let _ = writeln!(
                x,
                r#"      <geom class="{class}" type="cylinder" size="{} {}" pos="0 0 {}" material="{material}" density="600"/>"#,
                m(0.042),
                m(0.004),
                m(-0.016)
            );
            for k in 0..10 {
                let a = f64::from(k) * std::f64::consts::TAU / 10.0;
                let (ca, sa) = ((a / 2.0).cos(), (a / 2.0).sin());
                let _ = writeln!(
                    x,
                    r#"      <geom class="{class}" type="box" size="{} {} {}" pos="{} {} {}" quat="{} 0 0 {}" material="{material}" density="600"/>"#,
                    m(0.005),
                    m(0.019),
                    m(0.018),
                    m(0.058 * a.cos()),
                    m(0.058 * a.sin()),
                    m(0.0),
                    f6(ca),
                    f6(sa)
                );
            }
        }
        Shape::Sponge => {
            let _ = writeln!(
                x,
                r#"      <geom class="{class}" type="box" size="{} {} {}" material="{material}" density="150"/>"#,
                m(0.045),
                m(0.028),
                m(0.016)
            );
        }
    }
    x.push_str("    </body>\n");
}

fn write_actuators(x: &mut String) {
    x.push_str(
        r#"  <actuator>
    <position name="j1" joint="j1" kp="700" dampratio="1" ctrlrange="-3.4 3.4"/>
    <position name="j2" joint="j2" kp="900" dampratio="1" ctrlrange="-2.0 2.0"/>
    <position name="j3" joint="j3" kp="700" dampratio="1" ctrlrange="-2.8 2.8"/>
    <position name="j4" joint="j4" kp="350" dampratio="1" ctrlrange="-2.6 2.6"/>
    <position name="j5" joint="j5" kp="200" dampratio="1" ctrlrange="-3.6 3.6"/>
    <position name="finger_l" joint="finger_l" kp="400" dampratio="1" ctrlrange="0 0.04" forcerange="-15 15"/>
    <position name="finger_r" joint="finger_r" kp="400" dampratio="1" ctrlrange="0 0.04" forcerange="-15 15"/>
  </actuator>
"#,
    );
}

fn f3(v: f64) -> String {
    format!("{v:.3}")
}
fn f5(v: f64) -> String {
    format!("{v:.5}")
}
fn f6(v: f64) -> String {
    format!("{v:.6}")
}
